"""Property-based fuzzing (hypothesis) of the policy, checkpoint and config loaders and of the
command-line arguments: whatever comes in, only DerbenchError (the loaders) or one error line
and exit status 2 (the CLI) come out, never an IndexError, KeyError, struct.error, TypeError
or a traceback.

Every CLI example is built so that it cannot start real work: ``train`` always writes into a
folder that already holds results (or resumes from a damaged checkpoint), ``evaluate`` always
loads a damaged policy file, so a valid rest of the command line ends in a refusal.
"""

from __future__ import annotations

import io
import string
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from derbench.algos.checkpoint import (
    CHECKPOINT_FORMAT,
    POLICY_FORMAT,
    load_checkpoint,
    load_policy,
    save_checkpoint,
    save_policy,
    seal,
)
from derbench.algos.config import ALGOS, from_dict, load_toml, paper_config, run_identity, to_toml
from derbench.algos.policies import make_policy, policy_arch
from derbench.cli import main
from derbench.errors import DerbenchError

FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A valid policy file and checkpoint, and a folder for the fuzzed copies."""
    root = tmp_path_factory.mktemp("fuzz")
    torch.manual_seed(0)
    arch = policy_arch(kind="mlp", obs_dim=9, action_low=[-0.1] * 3, action_high=[0.1] * 3, hidden=(4,))
    policy = make_policy(arch, zero_init=False)
    # trained for 'oscillation': even an undamaged copy is refused by `evaluate --task imbalance`
    save_policy(root / "policy.pt", policy, {"algo": "ars", "task": "oscillation", "feeder": "ieee37"})
    identity = run_identity(paper_config("ars", "imbalance"))
    state = {"epoch": 3, "algorithm": {"policy": policy.state_dict(), "step": 3}, "hooks": {},
             "rng": {"torch": torch.get_rng_state()}}
    save_checkpoint(root / "checkpoint.pt", state, identity=identity)
    return {"root": root, "policy": (root / "policy.pt").read_bytes(),
            "checkpoint": (root / "checkpoint.pt").read_bytes(), "identity": identity}


@st.composite
def damaged(draw, good: bytes):
    """``good`` with bit flips, a cut, a random slice, random bytes or text."""
    kind = draw(st.sampled_from(["flips", "truncate", "splice", "random", "text"]))
    if kind == "flips":
        data = bytearray(good)
        for bit in draw(st.lists(st.integers(0, len(good) * 8 - 1), min_size=1, max_size=8)):
            data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)
    if kind == "truncate":
        return good[: draw(st.integers(0, len(good) - 1))]
    if kind == "splice":
        at = draw(st.integers(0, len(good) - 1))
        return good[:at] + draw(st.binary(min_size=1, max_size=64)) + good[at + 64:]
    if kind == "random":
        return draw(st.binary(max_size=512))
    return draw(st.text(max_size=200)).encode()


# Plain data of the kinds torch's safe loader returns, to build sealed but malformed payloads.
leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=8),
    st.builds(lambda n: torch.randn(n), st.integers(0, 4)),
)
plain = st.recursive(leaves, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                     st.dictionaries(st.text(max_size=6), kids, max_size=4)),
                     max_leaves=12)


# Architecture values: small sizes only, so a sealed fuzzed policy never allocates much.
arch_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-3, 32), st.floats(), st.text(max_size=6)),
    lambda kids: st.lists(kids, max_size=4), max_leaves=6,
)


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


class TestLoaders:
    @FUZZ
    @given(data=st.data())
    def test_damaged_policy_files(self, files, data):
        path = _write(files["root"] / "fuzzed_policy.pt", data.draw(damaged(files["policy"])))
        try:
            load_policy(path, expect_obs_dim=9)
        except DerbenchError:
            pass

    @FUZZ
    @given(data=st.data())
    def test_damaged_checkpoints(self, files, data):
        path = _write(files["root"] / "fuzzed_ckpt.pt", data.draw(damaged(files["checkpoint"])))
        try:
            load_checkpoint(path, expect_identity=files["identity"])
        except DerbenchError:
            pass

    @FUZZ
    @given(arch=st.dictionaries(st.sampled_from(
        ["kind", "obs_dim", "action_dim", "hidden", "activation", "bias", "squash", "action_low",
         "action_high", "std_floor", "std_min"]), arch_values, max_size=11),
        meta=plain, state=plain, version=st.sampled_from([1, 1, 2, "1"]))
    def test_sealed_but_malformed_policies(self, files, arch, meta, state, version):
        payload = seal({"format": POLICY_FORMAT, "version": version, "arch": arch, "metadata": meta,
                        "state_dict": state})
        buf = io.BytesIO()
        torch.save(payload, buf)
        path = _write(files["root"] / "sealed_policy.pt", buf.getvalue())
        try:
            load_policy(path)
        except DerbenchError:
            pass

    @FUZZ
    @given(body=st.dictionaries(st.sampled_from(["epoch", "identity", "algorithm", "rng", "hooks", "version"]),
                                plain, max_size=6))
    def test_sealed_but_malformed_checkpoints(self, files, body):
        buf = io.BytesIO()
        torch.save(seal({"format": CHECKPOINT_FORMAT, **body}), buf)
        path = _write(files["root"] / "sealed_ckpt.pt", buf.getvalue())
        try:
            load_checkpoint(path, expect_identity=files["identity"])
        except DerbenchError:
            pass

    @FUZZ
    @given(text=st.one_of(st.text(max_size=300), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
    def test_config_files_as_text(self, files, text):
        path = files["root"] / "fuzzed.toml"
        path.write_bytes(text.encode("utf-8", "surrogatepass"))
        try:
            load_toml(path)
        except DerbenchError:
            pass

    @FUZZ
    @given(algo=st.sampled_from(sorted(ALGOS)), data=st.dictionaries(
        st.sampled_from(["epochs", "seed", "step_size", "hidden", "noise", "gamma", "lr", "task",
                         "directions", "top_directions", "attack_share", "feeder", "bogus", "env"]),
        plain, max_size=5), feeder=st.one_of(st.none(), st.text(max_size=10)),
        env=st.one_of(st.none(), st.dictionaries(st.sampled_from(
            ["attack_share", "s_u", "episode_s", "regulator", "imb_shift", "extra", "nosuch"]), plain, max_size=3)))
    def test_config_tables(self, files, algo, data, feeder, env):
        path = files["root"] / "table.toml"
        if feeder is not None:
            data = {**data, "feeder": feeder}
        if env is not None:
            data = {**data, "env": env}
        try:
            cfg = from_dict(None, {"algo": algo, **data})
        except DerbenchError:
            return
        path.write_text(to_toml(cfg))  # a config that passed is written and read back unchanged
        assert load_toml(path) == cfg


# ----------------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def folders(files):
    root = files["root"]
    busy = root / "busy"  # holds results: a fresh `train` into it is refused
    busy.mkdir()
    (busy / "metrics.csv").write_text("epoch\n1\n")
    resumable = root / "resumable"
    resumable.mkdir()
    # another seed than the checkpoint's: even an undamaged checkpoint is refused
    (resumable / "config.toml").write_text(to_toml(paper_config("ars", "imbalance", seed=5)))
    return {"busy": busy, "resumable": resumable, "file": root / "policy.pt"}


text_arg = st.text(alphabet=string.printable + "é\u2028", max_size=12).filter(lambda s: "\0" not in s)
number_arg = st.one_of(text_arg, st.integers(-(2**70), 2**70).map(str),
                       st.sampled_from(["nan", "inf", "-inf", "1e400", "0", "-1", "1.5", ""]))
field = st.sampled_from(["step_size", "noise", "directions", "hidden", "seed", "epochs", "lr", "gamma",
                         "top_directions", "attack_share", "env.attack_share", "env.s_u",
                         "env.episode_s", "env.nosuch", "env", "policy", "nosuch", ""])
set_arg = st.builds(lambda k, v, sep: f"{k}{sep}{v}", field, number_arg, st.sampled_from(["=", "=", ":", ""]))


@st.composite
def train_argv(draw, folders, files):
    argv = ["train"]
    if draw(st.booleans()):
        argv += ["--resume", str(folders["resumable"])]
        ckpt = draw(damaged(files["checkpoint"]))
        (folders["resumable"] / "checkpoint.pt").write_bytes(ckpt)
    else:
        argv += ["--out", str(draw(st.sampled_from([folders["busy"], folders["file"]])))]
        argv += ["--algo", draw(st.sampled_from([*ALGOS, "dqn"]))]
    for opt in draw(st.lists(st.sampled_from(["--task", "--seed", "--epochs", "--feeder", "--set",
                                               "--config", "--logger"]), max_size=5)):
        if opt == "--task":
            argv += [opt, draw(st.sampled_from(["oscillation", "imbalance", "voltage"]))]
        elif opt == "--set":
            argv += [opt, draw(set_arg)]
        elif opt == "--config":
            cfg_file = files["root"] / "cli_config.toml"
            cfg_file.write_bytes(draw(st.binary(max_size=80)))
            argv += [opt, str(draw(st.sampled_from([cfg_file, files["root"], folders["file"]])))]
        elif opt == "--logger":
            argv += [opt, draw(st.sampled_from(["csv", "tensorboard"]))]
        else:
            argv += [opt, draw(number_arg)]
    return argv + ["--no-progress"]


@st.composite
def evaluate_argv(draw, files):
    policy = files["root"] / "cli_policy.pt"
    policy.write_bytes(draw(damaged(files["policy"])))
    argv = ["evaluate", "--policy", str(policy)]
    for opt in draw(st.lists(st.sampled_from(["--seed", "--episodes", "--attack", "--feeder", "--task"]),
                             max_size=4)):
        argv += [opt, draw(st.sampled_from(["imbalance", "none", "x"])) if opt == "--task" else draw(number_arg)]
    return argv


def _run_cli(argv, capsys) -> None:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse: usage errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, (argv, code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and "Traceback" not in err, (argv, err)


class TestCommandLine:
    @FUZZ
    @given(data=st.data())
    def test_train_arguments(self, folders, files, capsys, data):
        _run_cli(data.draw(train_argv(folders, files)), capsys)

    @FUZZ
    @given(data=st.data())
    def test_evaluate_arguments(self, files, capsys, data):
        _run_cli(data.draw(evaluate_argv(files)), capsys)
