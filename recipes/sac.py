"""Soft actor-critic from TorchRL's pieces (Collector, TensorDictReplayBuffer, SACLoss, SoftUpdate), written out.

Actor: MLP (64, 64) relu -> loc and a second MLP -> scale, TanhNormal over the action bounds;
two Q networks (64, 64) on (observation, action rescaled to [-1, 1]) with soft-updated target
copies (tau 0.005). Each epoch collects 8 episodes of the stochastic actor (one per env row)
into a uniform replay buffer (LazyTensorStorage, RandomSampler: no prioritized replay), then
takes 64 gradient steps on minibatches of 256 (Adam lr 1e-3 over actor, critics and the
temperature; rewards scaled by 0.1 for the critics; gamma 0.9; entropy target -dim + sum of
the log half-widths of the box). The saved policy is the deterministic tanh(loc). The pieces
are derbench.algos.sac.SAC; the values derbench.algos.config.paper_config (which reads
derbench/configs/<task>.toml, table [sac]; SAC is not in the paper: these are derbench's).

Run (writes OUT/config.toml, OUT/metrics.csv and, at the end, OUT/policy.pt):

    python recipes/sac.py --task oscillation --out runs/sac_oscillation
    python recipes/sac.py --task imbalance --backend torch --set updates_per_epoch=32

`derbench train --algo sac` runs these same pieces inside TorchRL's Trainer
(derbench.algos.sac.build: ReplayBufferTrainer at batch_process / process_optim_batch, the
soft update at post_optim, DefaultOptimizationStepper) and gives the same numbers for the
same config and seed; it also writes checkpoints (the replay buffer with them) and resumes
(--resume). This recipe does not resume: it trains from scratch into OUT (a folder holding
results is refused unless --force).
"""

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from derbench.algos.checkpoint import save_policy
from derbench.algos.config import apply_overrides, paper_config, to_toml
from derbench.algos.hooks import MetricsCSV
from derbench.algos.policies import to_module
from derbench.algos.run import feeder_env_factory, make_evaluator, policy_metadata
from derbench.algos.sac import LOSS_METRICS, SAC
from derbench.cli.common import set_torch_threads
from derbench.devices import check_device
from derbench.files import write_text_atomic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import main, run_folder  # noqa: E402  (recipes/_common.py)


@dataclass(frozen=True)
class Args:
    task: Literal["oscillation", "imbalance"] = "oscillation"
    """attack to defend against: 'oscillation' (VO) or 'imbalance' (VI)"""
    feeder: str = "ieee37"
    """feeder name passed to derbench.make_env"""
    seed: int = 0
    """seeds the torch RNG (initialisation, actions, minibatches) and the envs"""
    epochs: int | None = None
    """collector batches of episodes_per_epoch episodes (None: the table's, 300)"""
    backend: Literal["auto", "opendss", "torch", "compiled"] = "auto"
    """simulation engine of the training and evaluation envs ('auto': the fastest present)"""
    device: str = "cpu"
    """torch device of the envs, the networks and the optimiser: 'cpu' or 'cuda[:i]'"""
    out: str | None = None
    """run folder (default runs/sac_<task>_s<seed>)"""
    eval_every: int = 5
    """evaluate the deterministic policy every this many epochs and after the last (0: never)"""
    eval_episodes: int = 8
    """episodes per evaluation (the fixed evaluation scenarios 0..eval_episodes-1)"""
    force: bool = False
    """clear the results OUT already holds (without it such a folder is refused)"""
    set: tuple[str, ...] = ()
    """config overrides FIELD=VALUE (repeatable), e.g. --set updates_per_epoch=32 --set lr=3e-4"""


def train(args: Args) -> int:
    # ---- config: the [sac] table, then the command line (every value type-checked)
    epochs = {"epochs": args.epochs} if args.epochs is not None else {}
    cfg = paper_config("sac", args.task, feeder=args.feeder, seed=args.seed, backend=args.backend,
                       eval_every=args.eval_every, eval_episodes=args.eval_episodes, **epochs)
    cfg = apply_overrides(cfg, list(args.set))
    cfg = cfg.resolved(args.device)  # the engine by its concrete name, as derbench train stores it
    device = check_device(args.device)  # the envs', the networks' and Adam's
    out = run_folder(args.out or f"runs/sac_{cfg.task}_s{cfg.seed}", force=args.force)
    torch.manual_seed(cfg.seed)  # network initialisation, action sampling, minibatch draws
    set_torch_threads()  # one thread (DERBENCH_THREADS): small per-second tensors

    # ---- the pieces: an env of E rows (one episode each per epoch) and TorchRL's SAC parts
    env = feeder_env_factory(cfg, device)((cfg.episodes_per_epoch,), seed=cfg.seed)
    sac = SAC(cfg, env)  # actor, critics, SACLoss, SoftUpdate, Adam, replay buffer, collector
    sac.collector.iterations = cfg.epochs  # a fresh torchrl Collector per epoch: E whole episodes
    optimizer = sac.optimizer  # Adam over the actor's, the critics' and log alpha
    params = [p for group in optimizer.param_groups for p in group["params"]]
    evaluate = make_evaluator(cfg, feeder_env_factory(cfg, device)) if cfg.eval_every > 0 else None
    write_text_atomic(out / "config.toml", to_toml(cfg))
    metrics_csv, env_steps = MetricsCSV(out / "metrics.csv"), 0

    # ---- the loop: collect, store, then updates_per_epoch SAC steps with soft target updates
    for batch in sac.collector:  # [E, episode_steps] transitions of the stochastic actor
        epoch = sac.collector.iteration  # 1-based: the batch just collected
        batch = sac.transitions(batch)  # observation, action, next reward / done / observation
        batch["next", "truncated"][..., -1] = True  # each row's last step ends its episode
        flat = batch.reshape(-1).cpu()
        sac.buffer.extend(flat)  # the buffer keeps every epoch's transitions (up to buffer_size)
        env_steps += flat.numel()
        row = {"epoch": epoch, **sac.batch_metrics(flat)}  # mean return of the E episodes

        mean: dict[str, torch.Tensor] = {}
        for j in range(sac.optim_steps):
            minibatch = sac.scale_reward(sac.buffer.sample().to(sac.device))  # uniform draw
            losses = sac.loss(minibatch)  # actor, critics (against the targets) and temperature
            sum(v for k, v in losses.items() if k.startswith("loss")).backward()
            if sac.clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, sac.clip_norm)
            optimizer.step()
            optimizer.zero_grad()
            sac.update_targets()  # target <- (1 - tau) target + tau online
            for k in LOSS_METRICS:  # running mean over the steps
                v = losses[k].detach()
                mean[k] = v if j == 0 else mean[k] * j / (j + 1) + v / (j + 1)
        row.update({name: float(mean[k]) for k, name in LOSS_METRICS.items()})
        row["time/epoch_s"] = time.perf_counter() - sac.collector.started_at
        row["time/env_steps"] = float(env_steps)

        if evaluate is not None and (epoch % cfg.eval_every == 0 or epoch == cfg.epochs):
            row.update(evaluate(to_module(sac.policy)))  # deterministic tanh(loc), eval scenarios
        metrics_csv.write(row)
        print(f"epoch {epoch}/{cfg.epochs}  train {row['train/reward']:.2f}"
              + (f"  eval {row['eval/reward']:.2f}" if "eval/reward" in row else ""), flush=True)

    save_policy(out / "policy.pt", sac.policy, {**policy_metadata(cfg), "epoch": sac.collector.iteration})
    return 0


if __name__ == "__main__":
    sys.exit(main(train, Args, __doc__))
