"""``derbench leaderboard --ray``: the cells as Ray tasks give the local records and tables,
reuse and resume them, and a dead worker's cell resumes (real feeder, a tiny budget)."""

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from algos._standin import crash_after_epoch

from derbench.cli import main
from derbench.cluster import RaySettings
from derbench.leaderboard import run_leaderboard
from derbench.rundir import LOCK_NAME, left_by_dead_process

ray = pytest.importorskip("ray")

TINY = ["--tasks", "oscillation", "--algos", "adam-ars", "--epochs", "2",
        "--set", "directions=2", "--set", "top_directions=1", "--set", "env.episode_s=120",
        "--set", "eval_episodes=2", "--set", "checkpoint_every=1"]
TWO = [*TINY, "--seeds", "2"]
CELLS = ("adam-ars_oscillation_s0", "adam-ars_oscillation_s1")
# the only numbers that depend on the machine's speed or load
TIMING = {"train_wall_s", "run_wall_s", "curve_wall_s", "wall_to_95_s", "train_wall_s_mean",
          "train_wall_s_std", "wall_to_95_s_mean", "wall_to_95_s_std"}


def _csv(path):
    with path.open() as fh:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(fh)]


def _record(run):
    rec = json.loads((run / "record.json").read_text())
    for key in (*TIMING, "out_dir", "seal"):  # out_dir: the run folder, another one here; seal: of those
        rec.pop(key, None)
    rec["extra"].pop("loadavg_end")
    return rec


def _mtimes(out):
    return {p.relative_to(out): p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()}


# ---------------------------------------------------------------- refused before any work
def test_an_address_nobody_answers_fails_before_anything_is_written(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # even after the fixture: join it
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.2", 0))
        port = s.getsockname()[1]
    out = tmp_path / "lb"
    assert main(["leaderboard", *TWO, "--out", str(out), "--ray", f"127.0.0.2:{port}"]) == 2
    assert "no Ray cluster answers at 127.0.0.2" in capsys.readouterr().err
    assert not out.exists()


def test_bad_worker_counts_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["leaderboard", *TWO, "--out", str(tmp_path / "a"), "--ray", "--workers", "0"])
    assert exc.value.code == 2 and "--workers" in capsys.readouterr().err
    assert main(["leaderboard", *TWO, "--out", str(tmp_path / "b"), "--workers", "2"]) == 2
    assert "--workers needs --ray" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_lock_is_left_by_a_dead_process_only_when_its_pid_here_is_gone(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    here = socket.gethostname()
    for owner, left in [({"pid": int(dead.stdout), "host": here}, True),
                        ({"pid": os.getpid(), "host": here}, False),
                        ({"pid": int(dead.stdout), "host": here + "-other"}, False)]:
        (tmp_path / LOCK_NAME).write_text(json.dumps(owner))
        assert left_by_dead_process(tmp_path) is left, owner
    assert not left_by_dead_process(tmp_path / "none")


# ------------------------------------------------------------------------ on the cluster
@pytest.mark.slow  # ~220 s quiet: a whole leaderboard on Ray and locally
def test_ray_cells_give_the_local_tables_and_are_reused(tmp_path, ray_local):
    t0 = time.perf_counter()
    assert main(["leaderboard", *TWO, "--out", str(tmp_path / "local")]) == 0
    t1 = time.perf_counter()
    out = tmp_path / "ray"
    assert main(["leaderboard", *TWO, "--out", str(out), "--ray", "--workers", "2"]) == 0
    t2 = time.perf_counter()
    print(f"local {t1 - t0:.1f} s, --ray --workers 2 {t2 - t1:.1f} s")
    for name in ("leaderboard.csv", "runs.csv"):
        assert _csv(out / name) == _csv(tmp_path / "local" / name), name
    for cell in CELLS:
        assert _record(out / "runs" / cell) == _record(tmp_path / "local" / "runs" / cell)
    assert "**cells on Ray**: 2 task(s) at a time" in (out / "leaderboard.md").read_text()
    assert not list(out.glob(".derbench-probe-*"))  # the shared-folder probe cleans up

    # re-runs, on Ray and here, reuse every cell: nothing in runs/ is written again
    before = _mtimes(out)
    assert main(["leaderboard", *TWO, "--out", str(out), "--ray", "--workers", "2"]) == 0
    assert main(["leaderboard", *TWO, "--out", str(out)]) == 0
    assert _mtimes(out) == before
    assert _csv(out / "runs.csv") == _csv(tmp_path / "local" / "runs.csv")


@pytest.mark.slow
def test_a_cell_interrupted_here_resumes_on_ray(tmp_path, ray_local, monkeypatch):
    out = tmp_path / "lb"
    crash_after_epoch(monkeypatch, 2)  # epoch 2 of the first cell, before its checkpoint
    with pytest.raises(KeyboardInterrupt):
        main(["leaderboard", *TWO, "--out", str(out)])
    monkeypatch.undo()
    cut = out / "runs" / CELLS[0]
    assert (cut / "checkpoint.pt").is_file() and not (cut / "record.json").exists()
    initial = (cut / "initial.json").stat().st_mtime_ns
    assert main(["leaderboard", *TWO, "--out", str(out), "--ray", "--workers", "2"]) == 0
    assert (cut / "initial.json").stat().st_mtime_ns == initial  # resumed, not started again
    with (cut / "metrics.csv").open() as fh:
        assert [row["epoch"] for row in csv.DictReader(fh)] == ["1", "2"]
    assert json.loads((cut / "record.json").read_text())["curve_epochs"] == [0, 2]  # eval_every 3: the last epoch


@pytest.mark.slow
def test_a_cell_whose_worker_is_killed_is_rerun_and_resumes(tmp_path, ray_local):
    """Ray re-runs the task; the new worker takes over the dead one's lock and resumes."""
    out = tmp_path / "lb"
    cfg = dict(feeder="ieee37", budget="small", seeds=1, out_dir=out, algos=["adam-ars"],
               tasks=["oscillation"], log=None, overrides=[
                   "directions=2", "top_directions=1", "env.episode_s=120", "eval_episodes=2",
                   "checkpoint_every=1", "epochs=8"])
    result = {}
    thread = threading.Thread(target=lambda: result.update(
        done=run_leaderboard(**cfg, ray=RaySettings(workers=1))))
    thread.start()
    run = out / "runs" / CELLS[0]
    deadline = time.monotonic() + 120
    while not (run / "checkpoint.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    pid = json.loads((run / LOCK_NAME).read_text())["pid"]  # the worker's
    assert (run / "checkpoint.pt").exists() and not (run / "record.json").exists()
    os.kill(pid, signal.SIGKILL)
    thread.join(timeout=300)
    assert "done" in result and not (run / LOCK_NAME).exists()
    with (run / "metrics.csv").open() as fh:
        epochs = [row["epoch"] for row in csv.DictReader(fh)]
    assert epochs == [str(e) for e in range(1, 9)]  # each epoch once: resumed, not restarted
    assert json.loads((run / "record.json").read_text())["epochs"] == 8
