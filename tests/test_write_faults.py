"""Writes through a symlink and onto a full disk (issue 26): ``--out LINK`` writes the link's
target and keeps the link; a full disk (ENOSPC) names the file in the command's one line and
leaves the old file and no temp file behind."""

from __future__ import annotations

import errno
import os
from functools import partial

import pytest
from algos._standin import make_lqr_env

from derbench.algos import run
from derbench.cli import main
from derbench.cli.common import error_line
from derbench.files import atomic_write, check_writable, write_text_atomic


def _full_disk(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("relative", [False, True], ids=["absolute", "relative"])
def test_writing_through_a_symlink_replaces_its_target_not_the_link(tmp_path, relative):
    (tmp_path / "data").mkdir()
    target = tmp_path / "data" / "results.json"
    target.write_text("old")
    link = tmp_path / "results.json"
    link.symlink_to(os.path.relpath(target, tmp_path) if relative else target)
    assert check_writable(link) == link.absolute()
    write_text_atomic(link, "new")
    assert link.is_symlink() and link.resolve() == target.resolve()
    assert target.read_text() == "new"
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["results.json"]  # no temp


def test_a_full_disk_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    path.write_text("the previous epoch's")
    monkeypatch.setattr(os, "fsync", _full_disk)
    with pytest.raises(OSError) as caught:
        atomic_write(path, lambda f: f.write("x" * 1000))
    assert caught.value.errno == errno.ENOSPC
    assert error_line(caught.value) == f"{path}: No space left on device"
    assert path.read_text() == "the previous epoch's"
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # the temp file is gone


def test_train_on_a_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    factory = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=3, action_bound=0.1)
    monkeypatch.setattr(run, "feeder_env_factory", lambda cfg, device="cpu": factory)
    monkeypatch.setattr(os, "fsync", _full_disk)
    out = tmp_path / "run"
    code = main(["train", "--algo", "adam-ars", "--task", "imbalance", "--epochs", "2",
                 "--out", str(out), "--no-progress", "--set", "eval_every=0"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("derbench train: error: ") and err.endswith(": No space left on device")
    written = err.removeprefix("derbench train: error: ").removesuffix(": No space left on device")
    assert os.path.dirname(written) == str(out) and os.path.basename(written), err
