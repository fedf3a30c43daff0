"""SIGINT and SIGTERM end ``derbench train`` cleanly (issue 26): the checkpoint is kept whole,
one line says how to resume, the exit status is 128 + the signal, and the resume completes.

The default tests signal a real ``derbench train`` process training on the LQR stand-in env
(tests/algos/_standin.py, the feeder env swapped in by a two-line driver); the slow one
signals a run on the IEEE 13 feeder (the regulator's inner loop used to print ~40 lines).
"""

from __future__ import annotations

import csv
import os
import shlex
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest
import torch
from algos._standin import make_lqr_env

from derbench.algos import run
from derbench.algos.checkpoint import load_checkpoint
from derbench.cli import main
from derbench.interrupts import Interrupted, held, install, restore

REPO = Path(__file__).resolve().parents[1]
_FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=3, action_bound=0.1)
# `derbench <argv>` with the stand-in env (argv[1] "standin") or the real feeder env.
_DRIVER = """
import sys
from functools import partial
sys.path.insert(0, sys.argv[1])
if sys.argv[2] == "standin":
    from algos._standin import make_lqr_env
    from derbench.algos import run
    factory = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=3, action_bound=0.1)
    run.feeder_env_factory = lambda cfg, device="cpu": factory
from derbench.cli import main
sys.exit(main(sys.argv[3:]))
"""


def _derbench(env: str, *argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _DRIVER, str(REPO / "tests"), env, *argv],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _epochs(out: Path) -> list[int]:
    with open(out / "metrics.csv", newline="") as f:
        return [int(row["epoch"]) for row in csv.DictReader(f)]


def _mtime(path: Path) -> int | None:
    return path.stat().st_mtime_ns if path.is_file() else None


def _signal_after_a_checkpoint(proc: subprocess.Popen, out: Path, sig: int, timeout=240):
    """Send ``sig`` once ``out/checkpoint.pt`` is (re)written; the process's output."""
    before, deadline = _mtime(out / "checkpoint.pt"), time.monotonic() + timeout
    while _mtime(out / "checkpoint.pt") in (None, before):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no checkpoint in time"
        time.sleep(0.05)
    time.sleep(0.2)  # well inside training, maybe inside a write: it must finish first
    proc.send_signal(sig)
    return proc.communicate(timeout=timeout)


def _check_stopped(proc, out: Path, sig: int, stderr: str) -> tuple[int, list[str]]:
    """The exit status, the one line, an intact checkpoint; returns (its epoch, the command)."""
    assert proc.returncode == 128 + sig, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr  # no traceback
    assert lines[0].startswith(f"derbench train: stopped by {signal.Signals(sig).name}; "), lines
    assert "resume with: " in lines[0], lines
    command = shlex.split(lines[0].split("resume with: ", 1)[1])
    assert command[:4] == ["derbench", "train", "--resume", str(out)]
    epoch = int(load_checkpoint(out / "checkpoint.pt")["epoch"])  # whole: it loads and checks
    assert epoch >= 1 and _epochs(out)[:epoch] == list(range(1, epoch + 1))
    assert not (out / "derbench.lock").exists()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    return epoch, command


def test_a_signalled_train_keeps_its_checkpoint_says_how_to_resume_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "run"
    proc = _derbench("standin", "train", "--algo", "adam-ars", "--task", "imbalance",
                     "--epochs", "100000", "--out", str(out), "--no-progress",
                     "--set", "env.episode_s=90", "--set", "eval_every=0")
    _stdout, stderr = _signal_after_a_checkpoint(proc, out, signal.SIGINT)
    first, command = _check_stopped(proc, out, signal.SIGINT, stderr)
    assert command[4:] == ["--epochs", "100000", "--no-progress"]  # the run's own options
    # That command resumes the run; SIGTERM stops it the same way, further on.
    proc = _derbench("standin", *command[1:])
    _stdout, stderr = _signal_after_a_checkpoint(proc, out, signal.SIGTERM)
    epoch, again = _check_stopped(proc, out, signal.SIGTERM, stderr)
    assert again == command and epoch > first
    # The same command with fewer epochs (100000 would train for minutes) completes the run
    # (here, in this process: one interpreter less to start).
    monkeypatch.setattr(run, "feeder_env_factory", lambda cfg, device="cpu": _FACTORY)
    assert main([*command[1:4], "--epochs", str(epoch + 2), "--no-progress"]) == 0
    assert _epochs(out) == list(range(1, epoch + 3))


@pytest.mark.slow
def test_a_signalled_feeder_run_prints_one_line_not_the_regulator_traceback(tmp_path):
    out = tmp_path / "run"
    proc = _derbench("feeder", "train", "--algo", "adam-ars", "--task", "imbalance",
                     "--feeder", "ieee13", "--set", "backend=opendss", "--epochs", "50",
                     "--out", str(out), "--no-progress", "--set", "directions=1", "--set", "top_directions=1",
                     "--set", "env.episode_s=120", "--set", "eval_every=0")
    _stdout, stderr = _signal_after_a_checkpoint(proc, out, signal.SIGINT, timeout=600)
    epoch, command = _check_stopped(proc, out, signal.SIGINT, stderr)
    done = _derbench("feeder", *command[1:4], "--epochs", str(epoch + 1), "--no-progress")
    _stdout, stderr = done.communicate(timeout=600)
    assert done.returncode == 0, stderr
    assert _epochs(out) == list(range(1, epoch + 2))


def test_a_signal_inside_held_waits_for_the_block_then_raises():
    previous = install()
    try:
        finished = []
        with pytest.raises(Interrupted) as caught:
            with held():
                with held():  # nested: only the outermost block's end raises
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(0.01)  # (the handler runs between bytecodes)
                    finished.append("inner")
                finished.append("outer")
        assert finished == ["inner", "outer"]
        assert caught.value.exit_code == 143 and caught.value.name == "SIGTERM"
        with pytest.raises(Interrupted):  # outside a block: at once
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)
    finally:
        restore(previous)
    assert signal.getsignal(signal.SIGINT) is previous[signal.SIGINT]


def test_a_torch_error_quoted_in_a_refusal_keeps_whole_sentences(tmp_path):
    from derbench.algos.run import restore as restore_trainer
    from derbench.errors import DerbenchError

    class Trainer:
        def load_state_dict(self, state):
            torch.nn.Linear(9, 1).load_state_dict(torch.nn.Linear(9, 2).state_dict())

    with pytest.raises(DerbenchError) as caught:
        restore_trainer(Trainer(), {}, tmp_path / "checkpoint.pt")
    text = str(caught.value)
    # torch's reason comes after a line break (the first line alone was quoted); cut after
    # a whole sentence, past 300 characters
    assert "size mismatch for weight: copying a param with shape torch.Size([2, 9])" in text, text
    assert "\n" not in text and text.endswith("current model is torch.Size([1, 9]). ...)"), text
