"""Every policy input kind becomes the same TensorDict policy; bad ones are one line each."""

import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from derbench.errors import DerbenchError
from derbench.protocol.agents import Agent, as_agent, load_agent

OBS = torch.linspace(-1, 1, 4 * 9, dtype=torch.float32).reshape(4, 9)


def _td():
    return TensorDict({"observation": OBS.clone()}, batch_size=[4])


def _act(agent):
    return agent(_td())["action"]


def _write(path, text):
    path.write_text(text)
    return path


def test_none_is_no_defence():
    assert load_agent("none", task="imbalance") is None


def test_a_callable_on_arrays_and_one_on_tensordicts(tmp_path):
    mod = _write(tmp_path / "my_agent.py", (
        "import numpy as np\n"
        "from tensordict import TensorDictBase\n"
        "def arrays(obs):\n    return np.tile([0.01, -0.02, 0.03], (obs.shape[0], 1))\n"
        "def tds(td: TensorDictBase):\n"
        "    return td.set('action', td['observation'][..., :3] * 0.01)\n"
        "def wrong(obs):\n    return np.zeros((obs.shape[0], 2))\n"
        "def huge(obs):\n    return np.full((obs.shape[0], 3), 5.0)\n"))
    a = load_agent(f"{mod}:arrays", task="imbalance")
    assert a.kind == "arrays"
    assert torch.allclose(_act(a), torch.tensor([0.01, -0.02, 0.03]).expand(4, 3))
    t = load_agent(f"{mod}:tds", task="imbalance")
    assert t.kind == "tensordict" and torch.allclose(_act(t), OBS[:, :3] * 0.01)
    with pytest.raises(DerbenchError) as err:
        _act(load_agent(f"{mod}:wrong", task="imbalance"))
    assert "\n" not in str(err.value) and "shape [4, 2], expected [4, 3]" in str(err.value)
    h = load_agent(f"{mod}:huge", task="imbalance")
    with pytest.warns(UserWarning, match="clipped") as rec:
        assert torch.equal(_act(h), torch.full((4, 3), 0.1))
        _act(h)  # a second out-of-box call: no second warning
    assert len(rec) == 1


def test_an_importable_module_function():
    a = load_agent("derbench.rollout:zero_policy", task="oscillation")  # a TensorDict function
    assert torch.equal(_act(a), torch.zeros(4, 3))


def test_a_saved_tensordict_module(tmp_path):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(9, 3), torch.nn.Tanh())
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    torch.save(module, tmp_path / "agent.pt")
    a = load_agent(str(tmp_path / "agent.pt"), task="imbalance")
    assert a.kind == "tensordict"
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert torch.allclose(_act(a), net(OBS).clamp(-0.1, 0.1))


def test_a_derbench_policy_file_and_run_folder(tmp_path):
    from derbench.algos.checkpoint import save_policy
    from derbench.algos.policies import make_policy, policy_arch

    torch.manual_seed(0)
    arch = policy_arch(kind="mlp", obs_dim=9, action_low=[-0.1] * 3, action_high=[0.1] * 3)
    policy = make_policy(arch, zero_init=False)
    meta = {"algo": "adam-ars", "task": "imbalance", "feeder": "ieee13", "config": {}}
    save_policy(tmp_path / "policy.pt", policy, meta)
    for spec in (tmp_path, tmp_path / "policy.pt"):  # any feeder: the task is what must match
        a = load_agent(str(spec), task="imbalance")
        assert a.description["format"] == "derbench.policy"
        with torch.no_grad():
            assert torch.allclose(_act(a), policy(OBS))
    with pytest.raises(DerbenchError, match="task"):
        load_agent(str(tmp_path), task="oscillation")


@pytest.mark.parametrize("normalize", [True, False])
def test_an_sb3_model_with_its_action_box_and_vecnormalize(tmp_path, normalize):
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import derbench  # noqa: F401  (registers the Gymnasium ids)

    env = gymnasium.make("derbench/IEEE13-Imbalance-v0", normalize_actions=normalize)
    model = sb3.PPO("MlpPolicy", env, seed=0, n_steps=8, batch_size=8, device="cpu")  # not trained
    model.save(tmp_path / "agent.zip")
    obs = OBS.numpy()
    want, _ = model.predict(obs, deterministic=True)
    a = load_agent(str(tmp_path / "agent.zip"), task="imbalance")
    assert a.description["algo"] == "PPO" and a.description["vecnormalize"] is False
    scale = 0.1 if normalize else 1.0
    got = _act(a).numpy()
    np.testing.assert_allclose(got, np.clip(want * scale, -0.1, 0.1), rtol=1e-6)
    if normalize:  # with VecNormalize statistics beside the model
        venv = VecNormalize(DummyVecEnv([lambda: env]), norm_reward=False)
        venv.obs_rms.mean = np.arange(9, dtype=np.float64)
        venv.obs_rms.var = np.full(9, 4.0)
        venv.save(tmp_path / "vecnormalize.pkl")
        a = load_agent(str(tmp_path / "agent.zip"), task="imbalance")
        assert a.description["vecnormalize"] is True
        want, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
        np.testing.assert_allclose(_act(a).numpy(), np.clip(want * 0.1, -0.1, 0.1), rtol=1e-6)
    env.close()


def test_python_objects_and_bad_specs(tmp_path):
    f = as_agent(lambda obs: np.zeros((obs.shape[0], 3)), task="imbalance")
    assert isinstance(f, Agent) and f.kind == "arrays" and torch.equal(_act(f), torch.zeros(4, 3))
    for spec, msg in (
        ("no_such_module_xyz:f", "cannot import"),
        ("derbench.rollout:nothing_here", "has no"),
        (str(tmp_path / "missing.pt"), "not 'none', a file"),
        (str(tmp_path), "holds no policy.pt"),
    ):
        with pytest.raises(DerbenchError, match=msg) as err:
            load_agent(spec, task="imbalance")
        assert "\n" not in str(err.value)
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(DerbenchError, match="neither a derbench policy"):
        load_agent(str(tmp_path / "junk.pt"), task="imbalance")
