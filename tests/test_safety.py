"""Issue 9, "nothing lost, nothing silently wrong": run-folder locks, no overwriting, checked
numbers, checkpoints that know their run, digests, and the small file-safety items.

Training runs use the LQR stand-in env (tests/algos/_standin.py, seconds); the env items use
the real IEEE 37 feeder on OpenDSS. Second processes are real processes.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import typing
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import pytest
import torch
from algos._standin import crash_after_epoch, make_lqr_env
from tensordict import TensorDict

from derbench.algos import run as run_module
from derbench.algos.checkpoint import load_checkpoint, load_file, load_policy, save_policy
from derbench.algos.config import (
    ALGOS,
    ARSConfig,
    apply_overrides,
    load_toml,
    paper_config,
)
from derbench.algos.policies import make_policy, policy_arch
from derbench.algos.run import train
from derbench.cli import main
from derbench.envs.config import EnvConfig
from derbench.errors import DerbenchError
from derbench.files import atomic_write, clean_stale_temps, write_text_atomic
from derbench.rundir import LOCK_NAME, RunFolderLock
from derbench.typed import check_ranges

REPO = Path(__file__).resolve().parents[1]
FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=3, action_bound=0.1)
SMALL = ["--set", "env.episode_s=90", "--set", "eval_episodes=2", "--no-progress"]


def _cfg(algo="adam-ars", **kw):
    base = dict(epochs=3, env={"episode_s": 90}, eval_every=1, eval_episodes=2)  # 3 steps
    if algo == "ppo":
        base.update(update_epochs=1, minibatch_size=8)
    base.update(kw)
    return paper_config(algo, "imbalance", **base)


def _train(cfg, out, **kw):
    return train(cfg, out_dir=out, env_factory=FACTORY, progress=False, **kw)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def standin(monkeypatch):
    """The CLI trains on the LQR stand-in instead of the feeder env."""
    monkeypatch.setattr(run_module, "feeder_env_factory", lambda cfg, device="cpu": FACTORY)


def _one_error_line(err: str, *must: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for text in must:
        assert text in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------- 1. one owner per run folder
_HOLDER = """
import sys, time
from derbench.rundir import RunFolderLock
lock = RunFolderLock(folder=sys.argv[1]).acquire()
print("ready", flush=True)
sys.stdin.readline()
lock.release()
"""


@pytest.fixture
def holder():
    """``holder(folder)``: a second process that owns ``folder`` until its stdin closes."""
    procs = []

    def start(folder):
        proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(folder)], cwd=REPO,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


class TestRunFolderLock:
    def test_a_second_process_gets_one_line_naming_the_owner(self, tmp_path, holder, standin, capsys):
        out = tmp_path / "run"
        proc = holder(out)
        with pytest.raises(DerbenchError, match=f"in use by pid {proc.pid} on "):
            _train(_cfg(), out)
        assert main(["train", "--algo", "ars", "--task", "imbalance", "--out", str(out), *SMALL]) == 2
        _one_error_line(capsys.readouterr().err, f"pid {proc.pid}", "in use")
        assert not (out / "config.toml").exists()  # nothing of ours was written
        proc.stdin.close()
        proc.wait(timeout=30)
        assert not (out / LOCK_NAME).exists()  # released on exit
        _train(_cfg(), out)  # and the folder is free again
        assert not (out / LOCK_NAME).exists()

    def test_the_leaderboard_run_folders_are_locked_too(self, tmp_path, holder):
        from derbench.leaderboard import run_leaderboard, train_and_evaluate

        proc = holder(tmp_path)
        with pytest.raises(DerbenchError, match=f"pid {proc.pid}"):
            train_and_evaluate(_cfg(), out_dir=tmp_path)
        with pytest.raises(DerbenchError, match=f"pid {proc.pid}"):
            run_leaderboard(out_dir=tmp_path, log=None)

    def test_released_when_the_run_fails(self, tmp_path):
        def broken(*a, **k):
            raise RuntimeError("env construction failed")

        with pytest.raises(RuntimeError):
            train(_cfg(), out_dir=tmp_path, env_factory=broken, progress=False)
        assert not (tmp_path / LOCK_NAME).exists()

    def test_a_stale_lock_is_reported_and_force_takes_it_over(self, tmp_path, holder, standin, capsys):
        out = tmp_path / "run"
        _train(_cfg(epochs=2, checkpoint_every=1), out)
        proc = holder(out)
        proc.send_signal(signal.SIGKILL)  # killed: no chance to release
        proc.wait(timeout=30)
        assert (out / LOCK_NAME).exists()
        with pytest.raises(DerbenchError, match=f"stale lock from pid {proc.pid}.*no longer running"):
            _train(_cfg(epochs=3, checkpoint_every=1), out, resume=True)
        assert main(["train", "--resume", str(out), "--epochs", "3", "--no-progress"]) == 2
        _one_error_line(capsys.readouterr().err, "stale lock", "--force", LOCK_NAME)
        assert main(["train", "--resume", str(out), "--epochs", "3", "--no-progress", "--force"]) == 0
        assert [int(r["epoch"]) for r in _rows(out / "metrics.csv")] == [1, 2, 3]
        assert not (out / LOCK_NAME).exists()

    def test_reentrant_within_one_process(self, tmp_path):
        with RunFolderLock(folder=tmp_path):
            with RunFolderLock(folder=tmp_path):
                assert (tmp_path / LOCK_NAME).exists()
            assert (tmp_path / LOCK_NAME).exists()
        assert not (tmp_path / LOCK_NAME).exists()


# ------------------------------------------------------- 2. results are never overwritten
class TestNoOverwrite:
    def test_a_folder_without_checkpoint_keeps_its_metrics(self, tmp_path, standin, capsys):
        out = tmp_path / "run"
        _train(_cfg(epochs=12, eval_every=0), out)
        (out / "checkpoint.pt").unlink()  # e.g. copied without it
        assert len(_rows(out / "metrics.csv")) == 12
        with pytest.raises(DerbenchError, match="already holds a run.*--force"):
            _train(_cfg(epochs=1), out)
        args = ["train", "--algo", "adam-ars", "--task", "imbalance", "--epochs", "1", "--out", str(out)]
        assert main([*args, *SMALL]) == 2
        _one_error_line(capsys.readouterr().err, "already holds a run", "metrics.csv", "--force")
        assert len(_rows(out / "metrics.csv")) == 12  # 12 rows stay 12
        assert main([*args, *SMALL, "--force"]) == 0
        assert [int(r["epoch"]) for r in _rows(out / "metrics.csv")] == [1]
        assert _scalar_steps(out) == [1]  # the old logs/ went with --force

    @pytest.mark.parametrize("name", ["metrics.csv", "policy.pt", "config.toml", "logs"])
    def test_each_result_kind_blocks_a_fresh_run(self, tmp_path, name):
        (tmp_path / name).mkdir() if name == "logs" else (tmp_path / name).write_text("x")
        with pytest.raises(DerbenchError, match=f"already holds a run \\({name}\\)"):
            _train(_cfg(epochs=1), tmp_path)


def _scalar_steps(out: Path, name: str = "train/reward") -> list[int]:
    path = out / "logs" / "scalars" / f"{name}.csv"
    return [int(line.split(",")[0]) for line in path.read_text().splitlines()]


# ------------------------------------------------------------- 6. numbers are checked
class TestNumericFields:
    @pytest.mark.parametrize("text,field", [
        ("step_size=inf", "step_size"), ("noise=nan", "noise"), ("seed=-1", "seed"),
        ("adam_eps=-1e-8", "adam_eps"), ("hidden=16,-1", "hidden[1]"), ("reward_shift=-inf", "reward_shift"),
    ])
    def test_cli_rejects_non_finite_and_out_of_range_values(self, tmp_path, capsys, standin, text, field):
        out = tmp_path / "run"
        assert main(["train", "--algo", "adam-ars", "--task", "imbalance", "--out", str(out),
                     "--set", text, *SMALL]) == 2
        _one_error_line(capsys.readouterr().err, f"{field} must be")
        assert not (out / "policy.pt").exists()

    @pytest.mark.parametrize("kw,field", [
        (dict(s_u=math.nan), "s_u"), (dict(tolerance=-1.0), "tolerance"),
        (dict(max_iterations=0), "max_iterations"), (dict(w_meas=math.nan), "w_meas"),
        (dict(load_scale=-1), "load_scale"), (dict(load_scale=(-1.0, 1.0)), "load_scale[0]"),
        (dict(osc_w_out=math.inf), "osc_w_out"), (dict(tolerance=None), "tolerance"),
    ])
    def test_env_config_rejects_them(self, kw, field):
        with pytest.raises(DerbenchError, match=f"environment option {re_escape(field)} "):
            EnvConfig(**kw)
        with pytest.raises(DerbenchError, match=re_escape(field)):
            EnvConfig.from_overrides(**{k: list(v) if isinstance(v, tuple) else v for k, v in kw.items()})

    def test_env_config_defaults_and_none_pass(self):
        assert EnvConfig(osc_w_out=None, attack_share=None, attack_end_s=None).osc_w_out is None

    @pytest.mark.parametrize("algo", sorted(ALGOS))
    def test_every_numeric_training_field_is_checked(self, algo):
        cls = type(paper_config(algo, "imbalance"))
        hints = typing.get_type_hints(cls)
        numeric = [f.name for f in dataclasses.fields(cls) if _is_number_type(hints[f.name])]
        assert set(numeric) <= set(cls.RANGES), "every numeric field has a range"
        for name in numeric:
            tp = hints[name]
            if _is_tuple(tp):
                bad = [math.nan] if typing.get_args(_inner(tp))[0] is float else [-(2**70)]
            else:
                bad = math.inf if _is_float(tp) else -(2**70)
            with pytest.raises(DerbenchError, match=f"config field {re_escape(name)}(\\[0\\])? must"):
                apply_overrides(paper_config(algo, "imbalance"), {name: bad})

    def test_the_checker_checks_fields_missing_from_the_table(self):
        @dataclass(frozen=True)
        class Cfg:
            a: float = 1.0
            b: tuple[float, ...] = (1.0, 2.0)
            c: float | None = None
            d: int = 3
            e: str = "x"

        check_ranges(Cfg(), {"a": "[0, 1]", "missing_field": "[0, 1]"})
        with pytest.raises(DerbenchError, match="config field a must be in \\[0, 1\\], got 2.0"):
            check_ranges(Cfg(a=2.0), {"a": "[0, 1]"})
        with pytest.raises(DerbenchError, match="b\\[1\\] must be a finite number"):
            check_ranges(Cfg(b=(1.0, math.nan)), {})
        with pytest.raises(DerbenchError, match="c must be a finite number"):
            check_ranges(Cfg(c=-math.inf), {})
        with pytest.raises(DerbenchError, match="a may not be None"):
            check_ranges(Cfg(a=None), {})


def re_escape(text: str) -> str:
    import re

    return re.escape(text)


def _inner(tp):
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    return args[0] if typing.get_origin(tp) in (typing.Union, __import__("types").UnionType) else tp


def _is_tuple(tp) -> bool:
    return typing.get_origin(_inner(tp)) is tuple


def _is_float(tp) -> bool:
    return _inner(tp) is float


def _is_number_type(tp) -> bool:
    inner = _inner(tp)
    return inner in (int, float) or (_is_tuple(tp) and typing.get_args(inner)[0] in (int, float))


# --------------------------------------------------------- 7. a checkpoint knows its run
class TestRunIdentity:
    def test_another_seeds_checkpoint_is_refused(self, tmp_path, standin, capsys):
        a, b = tmp_path / "a", tmp_path / "b"
        _train(_cfg(seed=0), a)
        _train(_cfg(seed=1), b)
        shutil.copy(b / "checkpoint.pt", a / "checkpoint.pt")
        with pytest.raises(DerbenchError, match="belongs to another run \\(seed 1, this run 0\\)"):
            _train(_cfg(seed=0, epochs=5), a, resume=True)
        assert main(["train", "--resume", str(a), "--epochs", "5", "--no-progress"]) == 2
        _one_error_line(capsys.readouterr().err, "belongs to another run", "seed 1")
        assert len(_rows(a / "metrics.csv")) == 3  # nothing was mixed in

    def test_another_tasks_checkpoint_is_one_line_not_a_traceback(self, tmp_path, capsys, standin):
        a, b = tmp_path / "a", tmp_path / "b"
        _train(_cfg(), a)
        _train(paper_config("adam-ars", "oscillation", epochs=3, env={"episode_s": 90}, eval_every=1,
                            eval_episodes=2), b)
        shutil.copy(b / "checkpoint.pt", a / "checkpoint.pt")
        assert main(["train", "--resume", str(a), "--epochs", "5", "--no-progress"]) == 2
        _one_error_line(capsys.readouterr().err, "belongs to another run", "task 'oscillation'")

    def test_policies_and_checkpoints_carry_the_identity(self, tmp_path):
        cfg = _cfg(seed=7)
        _train(cfg, tmp_path)
        _, meta = load_policy(tmp_path / "policy.pt")
        ckpt = load_checkpoint(tmp_path / "checkpoint.pt", expect_identity=meta["identity"])
        assert meta["seed"] == 7 and meta["identity"] == ckpt["identity"]
        assert ckpt["identity"]["algo"] == "adam-ars" and len(ckpt["identity"]["config_sha256"]) == 64


# ---------------------------------------------------------------------- 8. integrity
def _policy_file(path: Path) -> Path:
    torch.manual_seed(0)
    arch = policy_arch(kind="mlp", obs_dim=9, action_low=[-0.1] * 3, action_high=[0.1] * 3,
                       hidden=(8,))
    policy = make_policy(arch, zero_init=False)
    return save_policy(path, policy, {"algo": "adam-ars", "task": "imbalance", "feeder": "ieee37"})


def _flip(data: bytes, bit: int) -> bytes:
    out = bytearray(data)
    out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


class TestIntegrity:
    def test_no_single_bit_flip_loads_other_weights(self, tmp_path):
        good = _policy_file(tmp_path / "policy.pt").read_bytes()
        ref_module, ref_meta = load_policy(tmp_path / "policy.pt")
        ref = ref_module.module.state_dict()
        rng = random.Random(9)
        outcomes = {"refused": 0, "identical": 0, "different": 0}
        bad = tmp_path / "flipped.pt"
        for bit in rng.sample(range(len(good) * 8), 400):
            bad.write_bytes(_flip(good, bit))
            try:
                module, meta = load_policy(bad)
            except DerbenchError:
                outcomes["refused"] += 1
                continue
            state = module.module.state_dict()
            same = state.keys() == ref.keys() and all(torch.equal(state[k], ref[k]) for k in ref)
            outcomes["identical" if same and meta == ref_meta else "different"] += 1
        print(f"400 single-bit flips of policy.pt: {outcomes}")
        assert outcomes["different"] == 0

    def test_a_flipped_checkpoint_is_refused_on_resume(self, tmp_path):
        from derbench.algos.checkpoint import content_digest

        _train(_cfg(), tmp_path)
        path = tmp_path / "checkpoint.pt"
        good = path.read_bytes()
        digest = content_digest(load_file(path))
        rng = random.Random(3)
        for bit in rng.sample(range(len(good) * 8), 2000):  # a flip torch itself does not notice
            path.write_bytes(_flip(good, bit))
            try:
                if content_digest(load_file(path)) != digest:
                    break
            except DerbenchError:
                continue
        else:  # pragma: no cover
            pytest.fail("no silent flip found")
        with pytest.raises(DerbenchError, match="corrupt: its content does not match its sha256"):
            _train(_cfg(epochs=4), tmp_path, resume=True)

    def test_pickled_code_is_still_refused(self, tmp_path):
        marker = tmp_path / "ran"

        class Evil:
            def __reduce__(self):
                return (os.system, (f"touch {marker}",))

        torch.save({"format": "derbench.policy", "x": Evil()}, tmp_path / "evil.pt")
        with pytest.raises(DerbenchError):
            load_policy(tmp_path / "evil.pt")
        assert not marker.exists()

    def test_a_policy_without_digest_is_refused(self, tmp_path):
        _policy_file(tmp_path / "p.pt")
        data = torch.load(tmp_path / "p.pt", weights_only=True)
        del data["sha256"]
        torch.save(data, tmp_path / "old.pt")
        with pytest.raises(DerbenchError, match="no sha256 digest"):
            load_policy(tmp_path / "old.pt")


# --------------------------------------------------------------------- 10. small items
_KILLED_WRITER = """
import os, signal, sys
from derbench.files import atomic_write
def write(f):
    f.write("half a file")
    f.flush()
    os.kill(os.getpid(), signal.SIGKILL)
atomic_write(sys.argv[1], write)
"""


class TestSmallItems:
    def test_a_killed_writer_leaves_a_temp_file_that_is_found_and_cleaned(self, tmp_path):
        target = tmp_path / "policy.pt"
        proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(target)], cwd=REPO)
        assert proc.wait(timeout=60) == -signal.SIGKILL
        temps = [p.name for p in tmp_path.iterdir()]
        assert len(temps) == 1 and temps[0].startswith(f".policy.pt.{proc.pid}.")  # names its writer
        assert temps[0].endswith(".tmp") and not target.exists()
        legacy = tmp_path / ".metrics.csv.abcd1234.tmp"  # an older derbench's name
        legacy.write_text("x")
        alive = tmp_path / f".other.{os.getppid()}.0123abcd.tmp"  # a live writer's: kept
        alive.write_text("x")
        with RunFolderLock(folder=tmp_path):  # taking the folder cleans the dead writers'
            pass
        assert sorted(p.name for p in tmp_path.iterdir()) == [alive.name]
        assert clean_stale_temps(tmp_path) == []

    def test_no_duplicate_epoch_rows_in_logs_after_a_crash_and_resume(self, tmp_path, monkeypatch):
        cfg = _cfg(epochs=7, checkpoint_every=2, eval_every=0)
        crash_after_epoch(monkeypatch, 5)  # killed after epoch 5 was logged, before its checkpoint
        with pytest.raises(KeyboardInterrupt):
            _train(cfg, tmp_path)
        monkeypatch.undo()
        assert _scalar_steps(tmp_path) == [1, 2, 3, 4, 5]
        _train(cfg, tmp_path, resume=True)
        assert _scalar_steps(tmp_path) == [1, 2, 3, 4, 5, 6, 7]
        assert _scalar_steps(tmp_path, "time/epoch_s") == [1, 2, 3, 4, 5, 6, 7]
        assert [int(r["epoch"]) for r in _rows(tmp_path / "metrics.csv")] == list(range(1, 8))

    def test_resume_with_fewer_epochs_keeps_config_toml(self, tmp_path, standin, capsys):
        _train(_cfg(epochs=12, eval_every=0), tmp_path)
        before = (tmp_path / "config.toml").read_bytes()
        assert main(["train", "--resume", str(tmp_path), "--epochs", "5", "--no-progress"]) == 0
        assert "already trained" in capsys.readouterr().out
        assert (tmp_path / "config.toml").read_bytes() == before
        assert load_toml(tmp_path / "config.toml").epochs == 12
        assert main(["train", "--resume", str(tmp_path), "--epochs", "13", "--no-progress"]) == 0
        assert load_toml(tmp_path / "config.toml").epochs == 13  # raising them is recorded

    @pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
    def test_atomic_files_honour_the_umask(self, tmp_path, umask, mode):
        old = os.umask(umask)
        try:
            path = write_text_atomic(tmp_path / "a.txt", "x")
            binary = atomic_write(tmp_path / "b.pt", lambda f: f.write(b"x"), binary=True)
        finally:
            os.umask(old)
        assert path.stat().st_mode & 0o777 == mode and binary.stat().st_mode & 0o777 == mode

    def test_a_failed_train_leaves_no_config_behind(self, tmp_path, capsys):
        out = tmp_path / "run"
        args = ["train", "--algo", "ars", "--task", "imbalance", "--epochs", "1", "--out", str(out)]
        with pytest.raises(SystemExit) as exit_:  # the parser knows the feeders: nothing written
            main([*args, "--feeder", "ieee99", "--no-progress"])
        assert exit_.value.code == 2
        _one_error_line(capsys.readouterr().err, "ieee99")
        assert not out.exists()
        with pytest.raises(ValueError, match="ieee99"):  # the real feeder loader, from Python
            train(apply_overrides(_cfg(), {"feeder": "ieee99"}), out_dir=out, progress=False)
        assert sorted(p.name for p in out.iterdir()) == []
        with pytest.raises(ValueError, match="ieee99"):  # and again: not "already holds a run"
            train(apply_overrides(_cfg(), {"feeder": "ieee99"}), out_dir=out, progress=False)

    def test_an_all_false_reset_mask_resets_nothing(self):
        import derbench

        env = derbench.make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=0,
                                episode_s=90, attack_start_s=30)
        td = env.rand_step(env.reset())
        t_before = env.sim.t.clone()
        none = torch.zeros(2, 1, dtype=torch.bool)
        present = env._reset(TensorDict({"_reset": none}, batch_size=[2]))
        torch.testing.assert_close(present["observation"], td["next", "observation"])
        # through TorchRL's reset (rows not reset keep the caller's values)
        out = env.reset(td["next"].clone().set("_reset", none))
        torch.testing.assert_close(out["observation"], td["next", "observation"])
        assert torch.equal(env.sim.t, t_before)

    @pytest.mark.parametrize("argv,option", [
        (["evaluate", "--seed", "-1"], "--seed"),
        (["evaluate", "--seed", str(2**62)], "--seed"),
        (["evaluate", "--episodes", "0"], "--episodes"),
        (["train", "--algo", "ars", "--task", "imbalance", "--seed", "-1", "--out", "x"], "--seed"),
        (["demo", "--eval-seed", "-5"], "--eval-seed"),
    ])
    def test_seed_and_episode_options_name_themselves(self, capsys, argv, option):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        _one_error_line(capsys.readouterr().err, f"argument {option}:")

    def test_seed_times_episodes_stays_inside_int64(self):
        from derbench.algos.config import SEED_MAX
        from derbench.cli.common import EPISODES_MAX

        assert (SEED_MAX + 1) * EPISODES_MAX < 2**63
        with pytest.raises(DerbenchError, match="seed must be in"):
            ARSConfig(seed=2**40)

    def test_one_atomic_writer(self):
        """Every module but derbench/files.py writes through files.atomic_write, never a temp
        file and rename of its own."""
        paths = [p for p in (REPO / "derbench").rglob("*.py") if p != REPO / "derbench" / "files.py"]
        for path in paths:
            text = path.read_text()
            for needle in ("os.replace(", "os.rename(", ".rename(", "mkstemp(", "NamedTemporaryFile",
                           ".tmp\")", "tmp.replace("):
                assert needle not in text, f"{path.relative_to(REPO)} writes files itself ({needle})"

