"""The algorithm registry: an algorithm registered once (here a toy, defined in this file
only) is trained by ``train``, accepted by the command line and budgeted by the leaderboard,
with no other module touched; unknown names are one line listing the known ones."""

import re
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import ClassVar

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from derbench.algos import registry
from derbench.algos.checkpoint import load_policy
from derbench.algos.trainconfig import TrainConfig
from derbench.errors import DerbenchError

from ._standin import make_lqr_env, steps

FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=4, action_bound=0.1)
PACKAGE = Path(__file__).resolve().parents[2] / "derbench"


@dataclass(frozen=True)
class ToyConfig(TrainConfig):
    """Pull a linear policy's actions towards 0 by gradient descent (a stand-in algorithm)."""

    algo: ClassVar[str] = "toy"
    RANGES: ClassVar[dict[str, str]] = {**TrainConfig.RANGES, "lr": "(0, inf)"}

    lr: float = 0.5
    """SGD step size"""


class ToyLoss(nn.Module):
    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, batch):
        return TensorDict({"loss_toy": self.policy(batch["observation"]).pow(2).mean()}, [])


def build_toy(cfg, env_factory, ray=None):
    from derbench.algos.hooks import LossMetricsHook, TrainMetricsHook
    from derbench.algos.policies import make_policy, policy_arch, to_module
    from derbench.algos.ppo import EpisodeCollector
    from derbench.algos.trainer import EpochTrainer

    env = env_factory((4,), seed=cfg.seed)
    spec = env.action_spec_unbatched
    policy = make_policy(policy_arch(kind="linear", obs_dim=9, action_low=spec.space.low,
                                     action_high=spec.space.high, squash="tanh"), zero_init=False)
    trainer = EpochTrainer(
        name=cfg.algo, collector=EpisodeCollector(env, to_module(policy), frames_per_batch=4 * cfg.episode_steps),
        loss_module=ToyLoss(policy), optimizer=torch.optim.SGD(policy.net.parameters(), lr=cfg.lr),
        policy=policy, env=env, epochs=cfg.epochs,
    )
    TrainMetricsHook(lambda b: {"train/reward": float(b["next", "reward"].sum()) / 4}).register(trainer)
    LossMetricsHook({"loss_toy": "loss/toy"}).register(trainer)
    return trainer


@pytest.fixture
def toy():
    entry = registry.register(registry.Algorithm(
        "toy", "Toy", "actions pulled to zero", config=f"{__name__}:ToyConfig",
        build=f"{__name__}:build_toy", budgets={"small": 2}, tables=False,
    ))
    yield entry
    registry.unregister("toy")


def test_a_registered_algorithm_trains_and_every_list_sees_it(toy, tmp_path, capsys):
    from derbench.algos.config import config_class, load_toml, paper_config, to_toml
    from derbench.algos.run import train
    from derbench.cli import build_parser
    from derbench.cli.train import build_config
    from derbench.leaderboard.budgets import budget_config

    # config: by name, from the class's defaults (no task table), written and read back
    assert config_class("toy") is ToyConfig and "toy" in registry.names()
    cfg = paper_config("toy", "imbalance", epochs=3, env=steps(4), eval_every=0)
    (tmp_path / "toy.toml").write_text(to_toml(cfg))
    assert load_toml(tmp_path / "toy.toml") == cfg
    # training: make_trainer builds it from the entry; the run folder is the usual one
    last = train(cfg, out_dir=tmp_path / "run", env_factory=FACTORY, progress=False)
    assert last["epoch"] == 3 and last["loss/toy"] >= 0
    torch.manual_seed(cfg.seed)  # the initial policy, as the run built it
    initial = build_toy(cfg, FACTORY).policy.net.state_dict()
    policy, meta = load_policy(tmp_path / "run" / "policy.pt")
    weights = {k.removeprefix("net."): v for k, v in policy.module.state_dict().items() if k.startswith("net.")}
    assert sum(v.norm() for v in weights.values()) < sum(v.norm() for v in initial.values())  # towards 0
    assert meta["algo"] == "toy" and meta["epoch"] == 3
    # command line: derbench train --algo toy, and the leaderboard's --algos
    args = build_parser().parse_args(["train", "--algo", "toy", "--task", "oscillation", "--out", str(tmp_path / "x")])
    assert isinstance(build_config(args)[0], ToyConfig)
    assert build_parser().parse_args(["leaderboard", "--out", str(tmp_path), "--algos", "toy"]).algos == ["toy"]
    # leaderboard: the entry's budget; Ray is refused for an in-process algorithm
    assert budget_config("toy", "oscillation", "small").epochs == 2
    with pytest.raises(DerbenchError, match="has no epochs for budget 'paper'"):
        budget_config("toy", "oscillation", "paper")
    with pytest.raises(DerbenchError, match="toy trains in this process only; --ray is for adam-ars, ars, ppo$"):
        from derbench.algos.builders import check_workers

        check_workers(cfg, 1)
    registry.unregister("toy")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--algo", "toy"])
    assert "invalid choice: 'toy'" in capsys.readouterr().err


def test_unknown_names_and_bad_entries_are_one_line():
    with pytest.raises(DerbenchError, match=r"unknown algorithm 'dqn': expected one of \['adam-ars', 'ars', 'ppo', 'sac'\]$"):
        registry.get("dqn")
    with pytest.raises(DerbenchError, match="'sac' is already registered"):
        registry.register(registry.get("sac"))
    with pytest.raises(DerbenchError, match="is not an import string 'module:attribute'"):
        registry.register(registry.Algorithm("x", "X", "", config="nocolon", build="a:b"))
    assert "x" not in registry.names()


def test_sac_was_added_without_touching_any_list():
    """The proof of the registry's claim on derbench itself: the name 'sac' is written in its
    registry entry, its own module and its task tables: no other module lists algorithms."""
    quoted = re.compile(r"""["']sac["']""")
    where = sorted(str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py") if quoted.search(p.read_text()))
    # (protocol/agents.py names Stable-Baselines3's SAC class, not derbench's algorithm)
    assert where == ["algos/registry.py", "algos/sac.py", "protocol/agents.py"]
    assert registry.get("sac").config_class().algo == "sac"
    assert all("[sac]" in (PACKAGE / "configs" / f"{t}.toml").read_text() for t in ("oscillation", "imbalance"))


def test_the_docs_table_is_the_registrys():
    text = (PACKAGE.parent / "docs" / "algorithms.md").read_text()
    rows = re.findall(r"^\| `([\w-]+)` \| [^|]+ \| (yes|no) \| (\d+) / (\d+) \|", text, re.M)
    assert rows == [(a.name, "yes" if a.ray else "no", str(a.epochs("small")), str(a.epochs("paper")))
                    for a in registry.algorithms()]
