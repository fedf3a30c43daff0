"""PPO baseline built from TorchRL's pieces (Collector, GAE, ClipPPOLoss, ProbabilisticActor), written out.

Actor: MLP (16, 16) tanh -> loc, state-independent scale, TanhNormal over the action bounds;
critic: ValueOperator around an MLP (16, 16). Each epoch collects 8 episodes (one per env row),
computes GAE (gamma 0.5, lambda 0.95) and runs `update_epochs` (10) passes of clipped-PPO
minibatch updates (clip 0.1, minibatches of 48, Adam lr 1e-3, gradient norm clipped at 1,
entropy 1e-3, critic 1); 300 epochs. The saved policy is the deterministic tanh(loc). The pieces
are derbench.algos.ppo.PPO; the values derbench.algos.config.paper_config (which reads
derbench/configs/<task>.toml, table [ppo]).

Run (writes OUT/config.toml, OUT/metrics.csv and, at the end, OUT/policy.pt):

    python recipes/ppo.py --task imbalance --out runs/ppo_imbalance
    python recipes/ppo.py --task oscillation --backend torch --set update_epochs=4

`derbench train --algo ppo` runs these same pieces inside TorchRL's Trainer
(derbench.algos.run.make_trainer: GAE and ReplayBufferTrainer at batch_process,
DefaultOptimizationStepper) and gives the same numbers for the same config and seed; it also
writes checkpoints and resumes (--resume). This recipe does not resume: it trains from scratch
into OUT (a folder holding results is refused unless --force).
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
from derbench.algos.run import (
    feeder_env_factory,
    make_evaluator,
    policy_metadata,
    ppo_parts,
)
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
    """collector batches of episodes_per_epoch episodes (None: the paper's, 300)"""
    backend: Literal["auto", "opendss", "torch", "compiled"] = "auto"
    """simulation engine of the training and evaluation envs ('auto': the fastest present)"""
    device: str = "cpu"
    """torch device of the envs, the policy and the optimiser: 'cpu' or 'cuda[:i]'"""
    out: str | None = None
    """run folder (default runs/ppo_<task>_s<seed>)"""
    eval_every: int = 5
    """evaluate the deterministic policy every this many epochs and after the last (0: never)"""
    eval_episodes: int = 8
    """episodes per evaluation (the fixed evaluation scenarios 0..eval_episodes-1)"""
    force: bool = False
    """clear the results OUT already holds (without it such a folder is refused)"""
    set: tuple[str, ...] = ()
    """config overrides FIELD=VALUE (repeatable), e.g. --set update_epochs=4 --set lr=3e-4"""


def train(args: Args) -> int:
    # ---- config: the paper's values, then the command line (every value type-checked)
    epochs = {"epochs": args.epochs} if args.epochs is not None else {}
    cfg = paper_config("ppo", args.task, feeder=args.feeder, seed=args.seed, backend=args.backend,
                       eval_every=args.eval_every, eval_episodes=args.eval_episodes, **epochs)
    cfg = apply_overrides(cfg, list(args.set))
    cfg = cfg.resolved(args.device)  # the engine by its concrete name, as derbench train stores it
    device = check_device(args.device)  # the envs', the networks' and Adam's
    out = run_folder(args.out or f"runs/ppo_{cfg.task}_s{cfg.seed}", force=args.force)
    torch.manual_seed(cfg.seed)  # network initialisation, action sampling, minibatch order
    set_torch_threads()  # one thread (DERBENCH_THREADS): small per-second tensors

    # ---- the pieces: an env of E rows (one episode each per epoch) and TorchRL's PPO parts
    env = feeder_env_factory(cfg, device)((cfg.episodes_per_epoch,), seed=cfg.seed)
    ppo = ppo_parts(cfg, env)  # actor, critic, GAE, ClipPPOLoss, Adam, replay buffer, collector
    ppo.collector.iterations = cfg.epochs  # a fresh torchrl Collector per epoch: E whole episodes
    optimizer = ppo.optimizer  # Adam over the actor's and the critic's parameters
    params = [p for group in optimizer.param_groups for p in group["params"]]
    evaluate = make_evaluator(cfg, feeder_env_factory(cfg, device)) if cfg.eval_every > 0 else None
    write_text_atomic(out / "config.toml", to_toml(cfg))
    metrics_csv, env_steps = MetricsCSV(out / "metrics.csv"), 0

    # ---- the loop: collect, GAE, then update_epochs passes of minibatch steps
    for batch in ppo.collector:  # [E, episode_steps] transitions of the stochastic actor
        epoch = ppo.collector.iteration  # 1-based: the batch just collected
        batch = ppo.advantage_op(batch)  # GAE: "advantage" and "value_target" (no grad)
        flat = batch.reshape(-1)
        ppo.buffer.empty()  # this epoch's transitions only, sampled without replacement
        ppo.buffer.extend(flat)
        env_steps += flat.numel()
        row = {"epoch": epoch, **ppo.batch_metrics(flat)}  # mean return of the E episodes

        mean: dict[str, torch.Tensor] = {}
        for j in range(ppo.optim_steps):  # update_epochs * (frames // minibatch_size) steps
            losses = ppo.loss(ppo.buffer.sample())  # ClipPPOLoss on one minibatch
            sum(v for k, v in losses.items() if k.startswith("loss")).backward()
            if ppo.clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, ppo.clip_norm)
            optimizer.step()
            optimizer.zero_grad()
            for k in ("objective", "critic", "entropy"):  # running mean over the steps
                v = losses[f"loss_{k}"].detach()
                mean[k] = v if j == 0 else mean[k] * j / (j + 1) + v / (j + 1)
        row.update({f"loss/{k}": float(v) for k, v in mean.items()})
        row["time/epoch_s"] = time.perf_counter() - ppo.collector.started_at
        row["time/env_steps"] = float(env_steps)

        if evaluate is not None and (epoch % cfg.eval_every == 0 or epoch == cfg.epochs):
            row.update(evaluate(to_module(ppo.policy)))  # deterministic tanh(loc), eval scenarios
        metrics_csv.write(row)
        print(f"epoch {epoch}/{cfg.epochs}  train {row['train/reward']:.2f}"
              + (f"  eval {row['eval/reward']:.2f}" if "eval/reward" in row else ""), flush=True)

    save_policy(out / "policy.pt", ppo.policy, {**policy_metadata(cfg), "epoch": ppo.collector.iteration})
    return 0


if __name__ == "__main__":
    sys.exit(main(train, Args, __doc__))
