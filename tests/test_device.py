"""``--device``: the env, the policy and the learner on one torch device.

Without a GPU the CPU tests put torch's *default* device on ``meta`` while derbench runs on
``"cpu"``: a tensor made without naming its device lands on ``meta`` and the first operation
mixing it with the run's tensors fails, which is where a CUDA run would have mixed a stray
CPU tensor with its CUDA ones. The results must also be the same bits as a plain run. The
CUDA tests run when a GPU is present and skip otherwise.
"""

import contextlib
import hashlib

import pytest
import torch

from derbench.algos.config import paper_config
from derbench.algos.run import train
from derbench.devices import check_device
from derbench.envs import make_env
from derbench.errors import DerbenchError
from derbench.evaluation import evaluate

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@contextlib.contextmanager
def stray_tensors_on_meta():
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


def _episode_digest(device="cpu", steps=None, **kw) -> str:
    env = make_env("ieee37", batch_size=2, seed=3, device=device, scenarios="train", **kw)
    td = env.reset()
    h = hashlib.sha256()
    for _ in range(steps or env.cfg.n_steps):
        td["action"] = torch.full(env.action_spec.shape, 0.02, device=device)
        td = env.step(td)["next"]
        assert td["observation"].device.type == torch.device(device).type
        for key in ("observation", "reward"):
            h.update(td[key].cpu().numpy().tobytes())
    return h.hexdigest()[:16]


SLOW = pytest.mark.slow  # ~10 s each: the default run keeps one case of each test


@pytest.mark.parametrize("kw", [
    dict(backend="torch"),  # IEEE 37's regulator under tap control
    pytest.param(dict(backend="torch", regulator="fixed", task="imbalance"), marks=SLOW),
    pytest.param(dict(backend="opendss"), marks=SLOW),
    pytest.param(dict(backend="torch", deploy="local"), marks=SLOW),
], ids=["torch", "torch-fixed-imbalance", "opendss", "deployed"])
def test_env_names_the_device_of_every_tensor(kw):
    """A whole episode (reset with its unsettled rows, the attack, tap moves) with no stray
    tensor, and the same bits as without the check."""
    plain = _episode_digest(**kw)
    with stray_tensors_on_meta():
        checked = _episode_digest(**kw)
    assert checked == plain


def _train(tmp_path, **kw):
    env = kw.pop("env", {})
    cfg = paper_config(kw.pop("algo", "adam-ars"), "oscillation", epochs=2, eval_every=1,
                       eval_episodes=2, backend="torch", directions=2, top_directions=1,
                       env={"episode_s": 60, **env}, **kw)
    last = train(cfg, out_dir=tmp_path, progress=False, device="cpu")
    state = torch.load(tmp_path / "policy.pt", weights_only=True)["state_dict"]
    return last, state


@pytest.mark.parametrize("kw", [dict(), pytest.param(dict(algo="ars", noise_adapt="snes"), marks=SLOW),
                                pytest.param(dict(env={"deploy": "local"}), marks=SLOW)],
                         ids=["adam-ars", "ars-snes", "deployed"])
def test_ars_training_names_the_device_of_every_tensor(tmp_path, kw):
    """Two Adam-ARS / ARS epochs with the evaluation and the checkpoints, no stray tensor,
    the same policy bit for bit."""
    last, plain = _train(tmp_path / "plain", **dict(kw))
    with stray_tensors_on_meta():
        last_checked, checked = _train(tmp_path / "checked", **dict(kw))
    assert last_checked["train/reward"] == last["train/reward"]
    assert last_checked["eval/reward"] == last["eval/reward"]
    assert plain.keys() == checked.keys()
    assert all(torch.equal(plain[k], checked[k]) for k in plain)


@SLOW
def test_evaluate_names_the_device_of_every_tensor():
    from derbench.algos.policies import make_policy, policy_arch, to_module

    torch.manual_seed(0)
    arch = policy_arch(kind="linear", obs_dim=9, action_low=[-0.1] * 3, action_high=[0.1] * 3)
    policy = to_module(make_policy(arch, zero_init=False))
    plain = evaluate(policy, episodes=2, backend="torch", task="oscillation").summary
    with stray_tensors_on_meta():
        checked = evaluate(policy, episodes=2, backend="torch", task="oscillation", device="cpu").summary
    assert checked["reward"] == plain["reward"] and checked["vo_attack_mean"] == plain["vo_attack_mean"]


def test_bad_devices_are_refused():
    from derbench.cluster.connect import RaySettings

    assert check_device("cpu") == torch.device("cpu")
    with pytest.raises(DerbenchError, match="unknown device"):
        check_device("gpu0")
    with pytest.raises(DerbenchError, match="'cpu' or 'cuda'"):
        check_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(DerbenchError, match="no CUDA device"):
            check_device("cuda")
    else:
        with pytest.raises(DerbenchError, match="Ray workers"):
            check_device("cuda", RaySettings())


def test_cli_refuses_cuda_without_a_gpu(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    from derbench.cli import main

    out = tmp_path / "run"
    assert main(["train", "--algo", "adam-ars", "--task", "oscillation", "--out", str(out), "--device", "cuda",
                 "--no-progress"]) != 0
    assert "no CUDA device" in capsys.readouterr().err
    assert not out.exists()  # refused before the folder was made


# -- on a GPU ---------------------------------------------------------------------------------
@cuda
def test_cuda_env_matches_the_cpu_on_a_smooth_episode():
    """The imbalance attack is smooth: CUDA and CPU agree point by point (they round
    differently, so not bit for bit)."""
    out = {}
    for device in ("cpu", "cuda"):
        env = make_env("ieee37", task="imbalance", batch_size=4, seed=1, device=device,
                       backend="torch", scenarios="eval")
        td = env.reset()
        rewards = []
        for _ in range(env.cfg.n_steps):
            td["action"] = torch.full(env.action_spec.shape, 0.03, device=device)
            td = env.step(td)["next"]
            assert td["reward"].device.type == device
            rewards.append(td["reward"].cpu())
        out[device] = torch.stack(rewards)
    torch.testing.assert_close(out["cuda"], out["cpu"], rtol=1e-6, atol=1e-6)


@cuda
@pytest.mark.parametrize("algo", ["adam-ars", "ppo"])
def test_cuda_training_end_to_end(tmp_path, algo):
    kw = dict(directions=2, top_directions=1) if algo == "adam-ars" else dict(episodes_per_epoch=2, minibatch_size=8)
    cfg = paper_config(algo, "imbalance", epochs=2, eval_every=1, eval_episodes=2, backend="torch",
                       env={"episode_s": 120}, **kw)
    last = train(cfg, out_dir=tmp_path, progress=False, device="cuda")
    assert last["epoch"] == 2 and torch.isfinite(torch.tensor(last["eval/reward"]))
    from derbench.algos.checkpoint import load_policy

    module, _ = load_policy(tmp_path / "policy.pt")  # saved from CUDA, loads on the CPU
    assert all(p.device.type == "cpu" for p in module.parameters())
    # and resumes on the CPU
    cfg3 = paper_config(algo, "imbalance", epochs=3, eval_every=1, eval_episodes=2, backend="torch",
                        env={"episode_s": 120}, **kw)
    assert train(cfg3, out_dir=tmp_path, resume=True, progress=False, device="cpu")["epoch"] == 3
