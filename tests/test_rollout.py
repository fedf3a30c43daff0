import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from derbench.algos.policies import make_policy, policy_arch, to_module
from derbench.errors import DerbenchError
from derbench.rollout import evaluate_policy, rollout, run_episodes


def done_spec(bs: torch.Size) -> Composite:
    flag = Categorical(2, shape=(*bs, 1), dtype=torch.bool)
    return Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=bs)


class StaggeredEnv(EnvBase):
    """Row ``i`` is done after ``i + 1`` steps (as when a power flow fails early); reward -1 per step,
    +100 after the row is done (which must be ignored)."""

    def __init__(self, rows=4):
        super().__init__(batch_size=torch.Size([rows]))
        bs = self.batch_size
        self.observation_spec = Composite(observation=Unbounded(shape=(*bs, 2)), shape=bs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, 1))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.done_spec = done_spec(bs)
        self.t = 0

    def _set_seed(self, seed):
        pass

    def _reset(self, tensordict=None, **kwargs):
        self.t = 0
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": torch.zeros(*self.batch_size, 2),
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=self.batch_size,
        )

    def _step(self, tensordict):
        self.t += 1
        rows = torch.arange(self.batch_size[0])
        over = (self.t > rows + 1).unsqueeze(-1)
        done = (self.t >= rows + 1).unsqueeze(-1)
        reward = torch.where(
            over, torch.full_like(done, 100.0, dtype=torch.float32), -torch.ones(*done.shape)
        )
        return TensorDict(
            {
                "observation": torch.full((*self.batch_size, 2), float(self.t)),
                "reward": reward,
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done.clone(),
            },
            batch_size=self.batch_size,
        )


def test_rows_that_finish_early_are_masked_and_the_rest_keep_running():
    env = StaggeredEnv(rows=4)
    policy = to_module(
        make_policy(policy_arch(kind="linear", obs_dim=2, action_low=[-1.0], action_high=[1.0]))
    )
    batch = run_episodes(env, policy, max_steps=50)
    assert batch.rollout.shape == (4, 4)  # stops once every row is done
    assert batch.steps.tolist() == [1, 2, 3, 4]
    assert batch.returns.tolist() == [-1.0, -2.0, -3.0, -4.0]
    assert batch.frames == 10
    assert batch.observations().shape == (10, 2)
    assert batch.last.tolist() == [0, 1, 2, 3]  # each row's first done
    assert batch.at_end(("next", "observation"))[:, 0].tolist() == [1.0, 2.0, 3.0, 4.0]
    assert evaluate_policy(env, policy, max_steps=50)["eval/reward"] == -2.5


def test_max_steps_caps_the_rollout():
    env = StaggeredEnv(rows=4)
    policy = to_module(
        make_policy(policy_arch(kind="linear", obs_dim=2, action_low=[-1.0], action_high=[1.0]))
    )
    batch = run_episodes(env, policy, max_steps=2)
    assert batch.steps.tolist() == [1, 2, 2, 2]


def test_the_per_second_rollout_needs_an_env_that_records_its_seconds():
    with pytest.raises(DerbenchError, match="record_seconds=True"):
        rollout(StaggeredEnv(rows=2), None, torch.zeros(2, dtype=torch.int64))


def test_a_rollout_holds_only_the_seconds_its_trace_keeps_and_the_trace_is_unchanged():
    from derbench.envs.feeder_env import make_env

    def run(keys):
        env = make_env(feeder="ieee13", task="oscillation", batch_size=(2,), seed=0, backend="torch",
                       record_seconds=True, episode_s=60, attack_start_s=20, warmup_s=5)
        return rollout(env, None, torch.arange(2), trace_keys=keys)

    full, few = run(("sim_time", "v", "vo_worst")), run(("vo_worst",))
    assert set(few.steps["next", "seconds"].keys()) == {"vo_worst", "solved"}
    assert "v" in full.steps["next", "seconds"].keys()
    assert torch.equal(few.trace["vo_worst"], full.trace["vo_worst"])
    assert torch.equal(few.batch.returns, full.batch.returns)
