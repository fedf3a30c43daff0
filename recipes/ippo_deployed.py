"""Independent PPO (IPPO) for the deployed setting, from TorchRL's multi-agent pieces, written out.

The env is derbench's TorchRL FeederEnv with deploy="local": one agent per inverter, each
seeing the 9 local features of its nearest three-phase node (observation [E, N, 9]) and
setting its own offsets (action [E, N, 3]); the reward is the feeder's, shared by every agent.
Actor: MultiAgentMLP (one set of weights shared by all N agents, each on its own observation:
the deployed policy is one copy per inverter) -> loc, scale of a TanhNormal over the action box.
Critic: MultiAgentMLP with centralised=False, so each agent's value sees only its own
observation (independent, not MAPPO). GAE and ClipPPOLoss run on the agent dimension, the
shared reward and done expanded to [E, T, N, 1] (the recipe of TorchRL's multi-agent PPO
tutorial). Each epoch: E whole episodes, GAE, `update_epochs` passes of minibatch steps.

Run (writes OUT/metrics.csv and OUT/policy.pt, the actor's weights):

    python recipes/ippo_deployed.py --feeder ieee13 --task oscillation --out runs/ippo13
    python recipes/ippo_deployed.py --epochs 2 --envs 2 --episode-s 150 --backend torch  # a smoke run

The same env as a PettingZoo ParallelEnv (for other MARL libraries) is
derbench.envs.pettingzoo.parallel_env (pip install 'derbench[marl]').
"""

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from derbench import make_env
from derbench.algos.hooks import MetricsCSV
from derbench.cli.common import set_torch_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import main, run_folder  # noqa: E402  (recipes/_common.py)


@dataclass(frozen=True)
class Args:
    task: Literal["oscillation", "imbalance"] = "oscillation"
    """attack to defend against: 'oscillation' (VO) or 'imbalance' (VI)"""
    feeder: str = "ieee13"
    """feeder name passed to derbench.make_env (ieee13: 15 inverters, the smallest)"""
    seed: int = 0
    """seeds the torch RNG (initialisation, actions, minibatches) and the envs"""
    epochs: int = 50
    """epochs of `envs` whole episodes each"""
    envs: int = 8
    """scenarios stepped together (one episode each per epoch)"""
    episode_s: int = 700
    """episode length in simulated seconds (30 s per decision; 700: the benchmark's)"""
    backend: Literal["auto", "opendss", "torch", "compiled"] = "auto"
    """simulation engine ('auto': the fastest present)"""
    hidden: int = 32
    """cells of each of the actor's and the critic's two hidden layers"""
    lr: float = 3e-4
    """Adam learning rate"""
    update_epochs: int = 4
    """passes over an epoch's transitions"""
    minibatch: int = 32
    """transitions (each with all N agents) per minibatch step"""
    gamma: float = 0.9
    """discount"""
    out: str | None = None
    """run folder (default runs/ippo_<feeder>_<task>_s<seed>)"""
    force: bool = False
    """clear the results OUT already holds (without it such a folder is refused)"""


def train(args: Args) -> int:
    out = run_folder(args.out or f"runs/ippo_{args.feeder}_{args.task}_s{args.seed}", force=args.force)
    torch.manual_seed(args.seed)
    set_torch_threads()  # one thread (DERBENCH_THREADS): small per-second tensors
    # a shorter episode keeps the attack inside it: launched at 40 % (the default 200 s of 700)
    short = {} if args.episode_s == 700 else dict(attack_start_s=int(0.4 * args.episode_s), warmup_s=20)
    env = make_env(args.feeder, args.task, batch_size=(args.envs,), seed=args.seed, deploy="local",
                   backend=args.backend, episode_s=args.episode_s, **short)
    n_agents, a_max = env.sim.n_inv, env.cfg.action_max

    # ---- actor: one shared MLP applied to each agent's own observation -> TanhNormal(loc, scale)
    actor_net = nn.Sequential(
        MultiAgentMLP(n_agent_inputs=9, n_agent_outputs=2 * 3, n_agents=n_agents, centralised=False,
                      share_params=True, depth=2, num_cells=args.hidden, activation_class=nn.Tanh),
        NormalParamExtractor(),  # [.., N, 6] -> loc, scale [.., N, 3]
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=TanhNormal,
        distribution_kwargs={"low": torch.full((3,), -a_max), "high": torch.full((3,), a_max)},
        return_log_prob=True,  # "action_log_prob" [E, N]: one log-probability per agent
    )
    # ---- critic: independent, each agent's value from its own observation only
    critic = ValueOperator(
        MultiAgentMLP(n_agent_inputs=9, n_agent_outputs=1, n_agents=n_agents, centralised=False,
                      share_params=True, depth=2, num_cells=args.hidden, activation_class=nn.Tanh),
        in_keys=["observation"],
    )
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-3, normalize_advantage=False)
    # the shared reward / done, expanded per agent, are what GAE and the loss read
    loss.set_keys(reward="agent_reward", done="agent_done", terminated="agent_terminated")
    loss.make_value_estimator(ValueEstimators.GAE, gamma=args.gamma, lmbda=0.95)
    optimizer = torch.optim.Adam(loss.parameters(), lr=args.lr)
    frames = args.envs * env.cfg.n_steps  # transitions per epoch, each with all N agents
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames), sampler=SamplerWithoutReplacement(),
                          batch_size=min(args.minibatch, frames))
    metrics_csv, env_steps = MetricsCSV(out / "metrics.csv"), 0

    for epoch in range(1, args.epochs + 1):
        t0 = time.perf_counter()
        # ---- collect E whole episodes (every row ends at episode_s together): [E, T]
        with torch.no_grad():
            batch = env.rollout(env.cfg.n_steps, actor, break_when_any_done=False)
        nxt = batch["next"]
        per_agent = lambda x: x.unsqueeze(-2).expand(*x.shape[:-1], n_agents, 1)  # noqa: E731
        for key in ("reward", "done", "terminated"):  # [E, T, 1] -> [E, T, N, 1]
            nxt.set(f"agent_{key}", per_agent(nxt[key]))
        with torch.no_grad():
            loss.value_estimator(batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
        flat = batch.reshape(-1)  # [E T] transitions
        env_steps += flat.numel()
        buffer.empty()  # this epoch's transitions only (on-policy)
        buffer.extend(flat)

        # ---- update_epochs passes of clipped-PPO minibatch steps
        steps = args.update_epochs * max(1, frames // args.minibatch)
        for _ in range(steps):
            losses = loss(buffer.sample())
            (losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]).backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optimizer.step()
            optimizer.zero_grad()

        episode_return = float(nxt["reward"].sum(-2).mean())  # mean over the E episodes
        metrics_csv.write({"epoch": epoch, "train/reward": episode_return,
                           "loss/objective": losses["loss_objective"].detach().item(),
                           "loss/critic": losses["loss_critic"].detach().item(),
                           "time/epoch_s": time.perf_counter() - t0, "time/env_steps": float(env_steps)})
        print(f"epoch {epoch}/{args.epochs}  train {episode_return:.2f}  agents {n_agents}", flush=True)

    torch.save({"actor": actor.state_dict(), "n_agents": n_agents, "args": vars(args)}, out / "policy.pt")
    return 0


if __name__ == "__main__":
    sys.exit(main(train, Args, __doc__))
