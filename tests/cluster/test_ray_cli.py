"""``derbench train --ray`` from the command line: a head killed mid-run resumes from its
checkpoint (with another worker count) to the same run, and bad input fails before any work.

Each run here starts its own private cluster in a subprocess (``ray.init(address="local")``
on 127.0.0.2), so no cluster is shared with the test process.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

pytest.importorskip("ray")

from derbench.cli import main  # noqa: E402
from derbench.cluster.connect import RAY_VERSIONS, require_ray  # noqa: E402
from derbench.errors import DerbenchError  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
TRAIN = ["train", "--algo", "adam-ars", "--task", "imbalance", "--set", "directions=2",
         "--set", "top_directions=1", "--set", "eval_every=0", "--no-progress"]


def derbench(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", "import sys; from derbench.cli import main; sys.exit(main())", *args],
        cwd=REPO, env=env, start_new_session=True, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, **kw,
    )


def rows(folder: Path) -> list[dict]:
    if not (folder / "metrics.csv").is_file():
        return []
    with open(folder / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k != "time/epoch_s"} for r in csv.DictReader(f)]


def policy(folder: Path) -> dict:
    return torch.load(folder / "policy.pt", weights_only=False)["state_dict"]


@pytest.mark.slow  # ~70 s quiet; the race it hit: tests/algos/test_resume.py, deterministic
def test_a_killed_head_resumes_from_its_checkpoint_to_the_same_run(tmp_path):
    full = derbench(*TRAIN, "--epochs", "3", "--out", str(tmp_path / "local"))
    head = derbench(*TRAIN, "--epochs", "3", "--out", str(tmp_path / "ray"), "--ray", "--workers", "2")
    try:
        deadline = time.time() + 300
        while len(rows(tmp_path / "ray")) < 1:  # the first epoch is checkpointed
            assert head.poll() is None, head.communicate()[0][-2000:]
            assert time.time() < deadline, "no epoch finished"
            time.sleep(0.2)
        os.killpg(head.pid, signal.SIGKILL)  # the head, its private cluster and its workers
        head.wait()
    finally:
        if head.poll() is None:
            os.killpg(head.pid, signal.SIGKILL)
    done = len(rows(tmp_path / "ray"))
    assert 1 <= done < 3
    # SIGKILL left the folder's lock behind: --force takes it over (the pid is gone)
    resumed = derbench("train", "--resume", str(tmp_path / "ray"), "--force", "--no-progress",
                       "--ray", "--workers", "1")
    out, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, out[-2000:]
    assert full.wait(timeout=600) == 0, full.communicate()[0][-2000:]
    assert len(rows(tmp_path / "local")) == 3
    assert rows(tmp_path / "ray") == rows(tmp_path / "local")
    want, got = policy(tmp_path / "local"), policy(tmp_path / "ray")
    assert all(torch.equal(want[k], got[k]) for k in want)


@pytest.mark.slow  # ~13 s: a node of its own
def test_a_node_without_derbench_is_refused_before_any_work(tmp_path):
    fake = tmp_path / "site"
    (fake / "derbench").mkdir(parents=True)
    (fake / "derbench" / "__init__.py").write_text("raise ImportError('not installed here')\n")
    script = textwrap.dedent(f"""
        import ray
        from derbench.cluster import RaySettings, connect
        # every worker process of this job finds the fake package first (its working dir)
        ray.init(address="local", _node_ip_address="127.0.0.2", num_cpus=1,
                 include_dashboard=False, runtime_env={{"working_dir": {str(fake)!r}}})
        try:
            connect(RaySettings(workers=1))
        except Exception as err:
            print("REFUSED", err)
    """)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300).stdout
    assert "REFUSED derbench is not installed on Ray node(s) 127.0.0.2" in out, out


def test_an_address_nobody_answers_fails_before_the_run_folder_exists(tmp_path, capsys):
    code = main([*TRAIN, "--epochs", "1", "--out", str(tmp_path / "run"), "--ray", "127.0.0.2:1"])
    assert code == 2
    assert "no Ray cluster answers at 127.0.0.2:1" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("address", ["nohost", "127.0.0.2:", "127.0.0.2:99999"])
def test_a_malformed_address_is_one_error_line(tmp_path, capsys, address):
    assert main([*TRAIN, "--out", str(tmp_path / "run"), "--ray", address]) == 2
    assert "Ray address must be HOST:PORT" in capsys.readouterr().err


def test_bad_worker_counts(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([*TRAIN, "--out", str(tmp_path / "a"), "--ray", "--workers", "0"])
    assert "--workers" in capsys.readouterr().err
    assert main([*TRAIN, "--out", str(tmp_path / "b"), "--ray", "--workers", "9"]) == 2
    assert "2N = 4 members" in capsys.readouterr().err
    assert main([*TRAIN, "--out", str(tmp_path / "c"), "--workers", "2"]) == 2
    assert "--workers needs --ray" in capsys.readouterr().err
    assert not any((tmp_path / d).exists() for d in "abc")


def test_ray_outside_the_supported_range_or_missing_names_the_extra(monkeypatch, tmp_path, capsys):
    (lo, hi) = RAY_VERSIONS
    for version in (f"{lo[0]}.{lo[1] - 1}.0", f"{hi[0]}.{hi[1]}.0"):
        with pytest.raises(DerbenchError, match=r"outside the range .*derbench\[ray\]"):
            require_ray(version)
    require_ray(f"{lo[0]}.{lo[1]}.1")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    assert main([*TRAIN, "--out", str(tmp_path / "run"), "--ray"]) == 2
    assert "pip install 'derbench[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
