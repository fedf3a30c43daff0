"""ARS (Mania et al. 2018), V2-t: the baseline of the paper's comparison, written out.

Each epoch perturbs the zero-initialised policy along N random directions, evaluates the 2N
policies theta +- nu * delta_k in ONE batched feeder env (common scenarios per +/- pair),
keeps the b best directions by max(r+, r-) and ascends  theta += alpha/(b sigma_R) sum (r+ - r-) delta
(torch.optim.SGD). `--set normalize_states=false` gives ARS-V1 (no state normalisation).
The paper's values (derbench.algos.config.paper_config, which reads
derbench/configs/<task>.toml, table [ars]):

    oscillation: linear policy, alpha 3e-3, nu 1e-2, N 8, b 4, 100 epochs
    imbalance:   MLP (16, 16) tanh, alpha 1e-2, nu 3e-2, N 16, b 8, 100 epochs

Run (writes OUT/config.toml, OUT/metrics.csv and, at the end, OUT/policy.pt):

    python recipes/ars.py --task imbalance --out runs/ars_imbalance
    python recipes/ars.py --task oscillation --backend torch --set normalize_states=false

`derbench train --algo ars` runs these same pieces inside TorchRL's Trainer
(derbench.algos.run.make_trainer) and gives the same numbers for the same config and seed; it
also writes checkpoints and resumes (--resume). This recipe does not resume: it trains from
scratch into OUT (a folder holding results is refused unless --force).
"""

import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from derbench.algos.ars import ARSLoss
from derbench.algos.checkpoint import save_policy
from derbench.algos.config import apply_overrides, paper_config, to_toml
from derbench.algos.hooks import MetricsCSV
from derbench.algos.policies import to_module
from derbench.algos.run import (
    ars_batch_metrics,
    feeder_env_factory,
    make_evaluator,
    policy_metadata,
    population_collector,
    resolve_workers,
)
from derbench.cli.common import ray_settings, set_torch_threads
from derbench.cluster import connect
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
    """seeds the directions, the scenarios, the torch RNG and the envs"""
    epochs: int | None = None
    """ARS iterations (None: the paper's, 100)"""
    backend: Literal["auto", "opendss", "torch", "compiled"] = "auto"
    """simulation engine of the training and evaluation envs ('auto': the fastest present)"""
    device: str = "cpu"
    """torch device of the envs, the policy and the optimiser: 'cpu' or 'cuda[:i]'"""
    out: str | None = None
    """run folder (default runs/ars_<task>_s<seed>)"""
    eval_every: int = 5
    """evaluate the deterministic policy every this many epochs and after the last (0: never)"""
    eval_episodes: int = 8
    """episodes per evaluation (the fixed evaluation scenarios 0..eval_episodes-1)"""
    force: bool = False
    """clear the results OUT already holds (without it such a folder is refused)"""
    set: tuple[str, ...] = ()
    """config overrides FIELD=VALUE (repeatable), e.g. --set directions=16 --set noise=0.02"""
    ray: str | None = None
    """roll the population out on Ray: HOST:PORT of a cluster's head, or 'local' for a private
    cluster on this machine (pip install 'derbench[ray]'; docs/scale-out.md)"""
    workers: int | None = None
    """with --ray: Ray actors sharing the 2N members (default: this machine's CPUs, at most 2N)"""
    worker_cpus: float = 1.0
    """with --ray: CPUs Ray reserves per worker"""


def train(args: Args) -> int:
    # ---- config: the paper's values, then the command line (every value type-checked)
    epochs = {"epochs": args.epochs} if args.epochs is not None else {}
    cfg = paper_config("ars", args.task, feeder=args.feeder, seed=args.seed, backend=args.backend,
                       eval_every=args.eval_every, eval_episodes=args.eval_episodes, **epochs)
    cfg = apply_overrides(cfg, list(args.set))
    cfg = cfg.resolved(args.device)  # the engine by its concrete name, as derbench train stores it
    ray = ray_settings(args)  # None without --ray; bad --ray / --workers fail here
    ray = ray and resolve_workers(cfg, ray)  # K checked against the 2N members
    device = check_device(args.device, ray)  # the envs', the policy's and Adam's
    out = run_folder(args.out or f"runs/ars_{cfg.task}_s{cfg.seed}", force=args.force)
    torch.manual_seed(cfg.seed)  # ARS seeds its own generators; this is for anything else
    set_torch_threads()  # one thread (DERBENCH_THREADS): small per-second tensors

    # ---- the pieces: one env of 2 N S rows, the zero policy, its population; with --ray the
    # rows run on K Ray actors that rebuild their directions from (seed, index), bitwise the same
    with connect(ray) if ray is not None else nullcontext():
        # zero-initialised: theta = 0, the paper's initial policy. Iteration j: directions
        # delta_k (k = jN .. jN+N-1), the 2N policies theta +- nu delta_k rolled out for one
        # episode each; the batch holds deltas, r_plus, r_minus, returns, states
        env, policy, collector = population_collector(
            cfg, feeder_env_factory(cfg, device), ray)
        # loss_ars = -(g . theta) with g = 1/(b sigma_R) sum_top-b (r+ - r-) delta held constant:
        # its gradient is -g, so a minimising SGD step of lr alpha is ARS's theta += alpha g
        loss_fn = ARSLoss(policy, top_directions=cfg.top_directions or cfg.directions)
        optimizer = torch.optim.SGD(policy.net.parameters(), lr=cfg.step_size)
        evaluate = make_evaluator(cfg, feeder_env_factory(cfg, device)) if cfg.eval_every > 0 else None
        write_text_atomic(out / "config.toml", to_toml(cfg))
        metrics_csv, env_steps = MetricsCSV(out / "metrics.csv"), 0

        # ---- the loop: one population rollout and one ascent step per epoch
        for batch in collector:
            epoch = collector.iteration  # 1-based: the rollout just done
            if cfg.normalize_states:  # ARS-V2: every visited state updates the running mean/std,
                states = batch["states"]  # per-row count, mean, m2, merged in row order
                policy.normalizer.merge_rows(states["count"], states["mean"], states["m2"])
                # (the step below does not read it: the trainer's NormalizerHook order, batch_process)
                policy.normalizer.sync()
            env_steps += int(batch["collector", "mask"].sum())
            row = {"epoch": epoch, **ars_batch_metrics(batch)}  # mean and best population return

            losses = loss_fn(batch)
            losses["loss_ars"].backward()  # .grad = -g on every parameter
            optimizer.step()
            optimizer.zero_grad()
            row["train/sigma_r"] = float(losses["sigma_r"])
            row["train/grad_norm"] = float(losses["g_norm"])
            row["time/epoch_s"] = time.perf_counter() - collector.started_at
            row["time/env_steps"] = float(env_steps)

            if evaluate is not None and (epoch % cfg.eval_every == 0 or epoch == cfg.epochs):
                row.update(evaluate(to_module(policy)))  # deterministic, fixed eval scenarios
            metrics_csv.write(row)
            print(f"epoch {epoch}/{cfg.epochs}  train {row['train/reward']:.2f}"
                  + (f"  eval {row['eval/reward']:.2f}" if "eval/reward" in row else ""), flush=True)

        save_policy(out / "policy.pt", policy, {**policy_metadata(cfg), "epoch": collector.iteration})
        return 0


if __name__ == "__main__":
    sys.exit(main(train, Args, __doc__))
