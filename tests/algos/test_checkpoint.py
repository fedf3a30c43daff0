import os

import pytest
import torch
from tensordict import TensorDict

from derbench.algos import checkpoint as ckpt
from derbench.algos.checkpoint import atomic_save, load_file, load_policy, save_policy
from derbench.algos.policies import make_policy, policy_arch

META = {
    "algo": "adam-ars",
    "task": "imbalance",
    "feeder": "ieee37",
    "config": {"directions": 16, "hidden": [16, 16]},
}


def _trained_policy(kind="mlp"):
    torch.manual_seed(0)
    arch = policy_arch(
        kind=kind, obs_dim=9, action_low=[-0.1] * 3, action_high=[0.1] * 3, squash="tanh"
    )
    policy = make_policy(arch, zero_init=False)
    policy.normalizer.update(torch.randn(64, 9) * 2 + 1)
    policy.normalizer.sync()
    return policy


class TestPolicyFile:
    @pytest.mark.parametrize("kind", ["linear", "mlp"])
    def test_round_trip_with_weights_only(self, tmp_path, kind):
        policy = _trained_policy(kind)
        path = save_policy(tmp_path / "policy.pt", policy, META)
        raw = torch.load(path, weights_only=True)  # plain data, no arbitrary pickle
        assert raw["format"] == "derbench.policy"
        module, meta = load_policy(
            path, expect_obs_dim=9, expect_task="imbalance", expect_feeder="ieee37"
        )
        obs = torch.randn(5, 9) * 3
        td = module(TensorDict({"observation": obs}, batch_size=[5]))
        torch.testing.assert_close(td["action"], policy(obs))
        assert not torch.equal(policy.normalizer(obs), obs)  # the normaliser travelled with it
        assert (
            meta["algo"] == "adam-ars"
            and meta["task"] == "imbalance"
            and meta["feeder"] == "ieee37"
        )
        assert meta["obs_dim"] == 9 and meta["action_dim"] == 3
        assert meta["config"] == META["config"]

    @pytest.mark.parametrize(
        "kwargs,match",
        [
            ({"expect_obs_dim": 12}, "obs_dim=9"),
            ({"expect_task": "oscillation"}, "task='imbalance'"),
            ({"expect_feeder": "ieee13"}, "feeder='ieee37'"),
        ],
    )
    def test_mismatched_policy_is_refused(self, tmp_path, kwargs, match):
        path = save_policy(tmp_path / "p.pt", _trained_policy(), META)
        with pytest.raises(ValueError, match=match):
            load_policy(path, **kwargs)

    def test_corrupt_and_truncated_files_raise_value_error(self, tmp_path):
        good = save_policy(tmp_path / "p.pt", _trained_policy(), META).read_bytes()
        (tmp_path / "trunc.pt").write_bytes(good[: len(good) // 2])
        (tmp_path / "junk.pt").write_bytes(b"not a torch file at all" * 10)
        (tmp_path / "empty.pt").write_bytes(b"")
        for name in ("trunc.pt", "junk.pt", "empty.pt"):
            with pytest.raises(ValueError, match="corrupt, truncated"):
                load_policy(tmp_path / name)

    def test_arbitrary_pickle_is_refused(self, tmp_path):
        torch.save({"format": "derbench.policy", "x": ValueError("evil")}, tmp_path / "pickle.pt")
        with pytest.raises(ValueError):
            load_policy(tmp_path / "pickle.pt")

    def test_other_files_are_not_policies(self, tmp_path):
        torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
        with pytest.raises(ValueError, match="not a derbench policy"):
            load_policy(tmp_path / "other.pt")
        payload = ckpt.policy_payload(_trained_policy(), META)
        payload["state_dict"]["net.0.weight"] = torch.zeros(16, 12)
        torch.save(ckpt.seal(payload), tmp_path / "shape.pt")  # a valid digest: shapes checked next
        with pytest.raises(ValueError, match="do not match its architecture"):
            load_policy(tmp_path / "shape.pt")
        with pytest.raises(FileNotFoundError):
            load_policy(tmp_path / "missing.pt")


class TestAtomicSave:
    def test_a_failed_write_leaves_the_old_file_and_no_temp_files(self, tmp_path, monkeypatch):
        path = tmp_path / "checkpoint.pt"
        atomic_save({"epoch": 1, "w": torch.ones(3)}, path)
        real_save = torch.save

        def crash(obj, f, *a, **k):
            real_save(obj, f, *a, **k)
            f.truncate(10)  # half-written ...
            raise OSError("disk full")  # ... and the process dies

        monkeypatch.setattr(torch, "save", crash)
        with pytest.raises(OSError, match="disk full"):
            atomic_save({"epoch": 2, "w": torch.zeros(3)}, path)
        monkeypatch.setattr(torch, "save", real_save)
        assert load_file(path)["epoch"] == 1
        assert os.listdir(tmp_path) == ["checkpoint.pt"]

    def test_replaces_atomically(self, tmp_path):
        path = tmp_path / "sub" / "x.pt"
        atomic_save({"a": 1}, path)
        atomic_save({"a": 2}, path)
        assert load_file(path) == {"a": 2}
        assert sorted(os.listdir(path.parent)) == ["x.pt"]
