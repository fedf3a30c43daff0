"""A small stand-in for the feeder env: a batched linear-quadratic regulator with the same keys.

``x_{t+1} = A x_t + B u_t`` with ``A`` slightly unstable, reward ``-(x'Qx + u'Ru)`` per step,
``observation = x * obs_scale + obs_offset`` (an offset/scale that state normalisation undoes),
``action`` bounded in ``[-action_bound, action_bound]``. Each row's initial state comes from its
``scenario_seed`` (or from the env's generator when the reset carries none); every row ends
after ``horizon`` steps. Diagnostics are written under ``("info", ...)`` like the feeder env.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


def done_spec(bs: torch.Size) -> Composite:
    flag = Categorical(2, shape=(*bs, 1), dtype=torch.bool)
    return Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=bs)


class LQREnv(EnvBase):
    batch_locked = True

    def __init__(
        self,
        *,
        batch_size=(8,),
        obs_dim: int = 4,
        action_dim: int = 2,
        horizon: int = 12,
        action_bound: float = 1.0,
        obs_offset: float = 0.0,
        obs_scale: float = 1.0,
        seed: int = 0,
    ) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        self.obs_dim, self.action_dim, self.horizon = obs_dim, action_dim, horizon
        self.obs_offset, self.obs_scale = obs_offset, obs_scale
        g = torch.Generator().manual_seed(1234)
        self.A = 1.02 * torch.eye(obs_dim) + 0.05 * torch.randn(obs_dim, obs_dim, generator=g)
        self.B = torch.randn(obs_dim, action_dim, generator=g)
        self.R = 0.1
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, obs_dim)),
            info=Composite(
                vo_worst=Unbounded(shape=bs),
                vi_worst=Unbounded(shape=bs),
                attack_active=Categorical(2, shape=bs, dtype=torch.bool),
                shape=bs,
            ),
            shape=bs,
        )
        self.action_spec = Bounded(-action_bound, action_bound, shape=(*bs, action_dim))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.done_spec = done_spec(bs)
        self.set_seed(seed)
        self._x = torch.zeros(*bs, obs_dim)
        self._t = 0

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def _obs(self, info_v: torch.Tensor) -> TensorDict:
        bs = self.batch_size
        return TensorDict(
            {
                "observation": self._x * self.obs_scale + self.obs_offset,
                "info": TensorDict(
                    {
                        "vo_worst": info_v,
                        "vi_worst": 0.5 * info_v,
                        "attack_active": torch.zeros(bs, dtype=torch.bool),
                    },
                    batch_size=bs,
                ),
            },
            batch_size=bs,
        )

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        bs = self.batch_size
        if tensordict is not None and "scenario_seed" in tensordict.keys():
            seeds = tensordict["scenario_seed"].reshape(-1).tolist()
        else:
            seeds = torch.randint(0, 2**31 - 1, (bs.numel(),), generator=self.rng).tolist()
        rows = [
            torch.randn(self.obs_dim, generator=torch.Generator().manual_seed(int(s)))
            for s in seeds
        ]
        self._x = torch.stack(rows).reshape(*bs, self.obs_dim)
        self._t = 0
        out = self._obs(self._x.abs().amax(-1))
        false = torch.zeros(*bs, 1, dtype=torch.bool)
        out.update({"done": false.clone(), "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        bs = self.batch_size
        u = tensordict["action"]
        cost = (self._x**2).sum(-1) + self.R * (u**2).sum(-1)
        self._x = self._x @ self.A.T + u @ self.B.T
        self._t += 1
        out = self._obs(self._x.abs().amax(-1))
        done = torch.full((*bs, 1), self._t >= self.horizon, dtype=torch.bool)
        out.update(
            {
                "reward": -cost.unsqueeze(-1),
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done.clone(),
            }
        )
        return out


def make_lqr_env(
    batch_size=(8,), *, seed: int = 0, scenarios: str | None = None, **kwargs
) -> LQREnv:
    """Env factory with the signature the trainer builders use (``scenarios`` is ignored)."""
    return LQREnv(batch_size=batch_size, seed=seed, **kwargs)


class BanditEnv(EnvBase):
    """One-step episodes: ``observation`` is a fixed vector, ``reward = -||action - target||^2``.

    With a linear policy ``a = M x`` the return of every row is a known function of ``M``,
    which makes an ARS update computable by hand.
    """

    batch_locked = True

    def __init__(
        self, *, batch_size=(4,), obs=(1.0, 2.0), target=(0.5, -0.25, 1.0), bound: float = 10.0
    ):
        super().__init__(batch_size=torch.Size(batch_size))
        self.obs = torch.tensor(obs)
        self.target = torch.tensor(target)
        bs = self.batch_size
        self.observation_spec = Composite(observation=Unbounded(shape=(*bs, len(obs))), shape=bs)
        self.action_spec = Bounded(-bound, bound, shape=(*bs, len(target)))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.done_spec = done_spec(bs)
        self.seen_seeds: list[torch.Tensor] = []

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def _reset(self, tensordict=None, **kwargs):
        bs = self.batch_size
        if tensordict is not None and "scenario_seed" in tensordict.keys():
            self.seen_seeds.append(tensordict["scenario_seed"].clone())
        false = torch.zeros(*bs, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": self.obs.expand(*bs, -1).clone(),
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=bs,
        )

    def _step(self, tensordict):
        bs = self.batch_size
        reward = -((tensordict["action"] - self.target) ** 2).sum(-1, keepdim=True)
        true = torch.ones(*bs, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": self.obs.expand(*bs, -1).clone(),
                "reward": reward,
                "done": true,
                "terminated": true.clone(),
                "truncated": torch.zeros_like(true),
            },
            batch_size=bs,
        )


class ContextBanditEnv(EnvBase):
    """One-step episodes with badly scaled contexts: ``x = offset + scale * z``, ``z ~ N(0, I)``
    from the row's ``scenario_seed``; ``reward = -||action - W z||^2``.

    A linear policy without bias can only reach reward 0 after the state normaliser has
    removed the offset and the scales (ARS-V2); ARS-V1 cannot.
    """

    batch_locked = True

    def __init__(
        self, *, batch_size=(8,), offset=(5.0, -3.0, 2.0), scale=(0.05, 20.0, 1.0), seed: int = 0
    ):
        super().__init__(batch_size=torch.Size(batch_size))
        self.offset, self.scale = torch.tensor(offset), torch.tensor(scale)
        self.W = torch.tensor([[0.8, -0.5, 0.3], [-0.2, 0.6, 0.9]])
        bs = self.batch_size
        self.observation_spec = Composite(observation=Unbounded(shape=(*bs, len(offset))), shape=bs)
        self.action_spec = Bounded(-5.0, 5.0, shape=(*bs, 2))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.done_spec = done_spec(bs)
        self.set_seed(seed)
        self._z = torch.zeros(*bs, len(offset))

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))

    def _reset(self, tensordict=None, **kwargs):
        bs = self.batch_size
        if tensordict is not None and "scenario_seed" in tensordict.keys():
            seeds = tensordict["scenario_seed"].reshape(-1).tolist()
        else:
            seeds = torch.randint(0, 2**31 - 1, (bs.numel(),), generator=self.rng).tolist()
        d = self.offset.numel()
        self._z = torch.stack(
            [torch.randn(d, generator=torch.Generator().manual_seed(int(s))) for s in seeds]
        )
        false = torch.zeros(*bs, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": self.offset + self.scale * self._z,
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=bs,
        )

    def _step(self, tensordict):
        bs = self.batch_size
        reward = -((tensordict["action"] - self._z @ self.W.T) ** 2).sum(-1, keepdim=True)
        true = torch.ones(*bs, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": self.offset + self.scale * self._z,
                "reward": reward,
                "done": true,
                "terminated": true.clone(),
                "truncated": torch.zeros_like(true),
            },
            batch_size=bs,
        )


def crash_after_epoch(monkeypatch, epoch: int) -> None:
    """Make training die (KeyboardInterrupt) right after ``epoch`` is logged, before its
    checkpoint; ``monkeypatch.undo()`` lets the next run train normally."""
    from derbench.algos import hooks

    original = hooks.LogHook.post_steps_log

    def crash(self, batch):
        original(self, batch)
        if self.trainer.epoch == epoch:
            raise KeyboardInterrupt

    monkeypatch.setattr(hooks.LogHook, "post_steps_log", crash)


def steps(n: int) -> dict:
    """The env fields of an ``n``-step episode (EnvConfig's 30 s steps): ``env=steps(n)``."""
    return {"episode_s": 30 * n}


def trainer_on(env, algo: str = "adam-ars", /, **fields):  # fields may hold the config's env
    """``make_trainer`` for ``algo`` with config ``fields`` (1 epoch, no evaluation), training
    on the stand-in ``env``."""
    from derbench.algos.config import config_class
    from derbench.algos.run import make_trainer

    cfg = config_class(algo)(**{"epochs": 1, "eval_every": 0, **fields})
    return make_trainer(cfg, lambda batch_size, *, seed, scenarios=None: env)
