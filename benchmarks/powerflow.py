"""Torch power-flow backend against the OpenDSS backend: simulated seconds per wall second.

    python benchmarks/powerflow.py                          # the docs/performance.md table
    python benchmarks/powerflow.py --feeders ieee37 --batch 256 --profile
    python benchmarks/powerflow.py --parts ars              # only the Adam-ARS epoch
    python benchmarks/powerflow.py --parts env --solver dense sparse --reps 2   # IEEE 8500 env
    python benchmarks/powerflow.py --parts env --env-feeder ieee37 --env-batch 128 --fuse   # IEEE 37 env

Workload (the same injections for both backends): by default *recorded* from the
environment -- an oscillation-attack training batch of ``B`` scenarios (random profile
windows, load / PV scaling, regulator taps), no defence, run on the torch backend; the solves
of the controlled seconds from 10 s before the attack starts are replayed to both backends,
each scenario with its taps (the IEEE 8500 row uses the synthetic workload). ``--workload synthetic`` instead swings every inverter's reactive
power by +-30 % of its rating with a 12 s period on top of the profiles (harsher: more
iterations per solve). Each backend first solves ``--warmup`` seconds (not timed), then
``--seconds``
timed seconds, cut in ``--rounds`` chunks run round-robin with the other backend (so both see
the same machine load; the median chunk counts); "sim s / s" is ``B x seconds / wall``. The
ratio column is torch / OpenDSS at the same ``B``, measured in this run (1 torch thread, as the
CLI and the tests use). With ``--opendss-cap C`` the OpenDSS backend is measured with ``C``
contexts for larger ``B`` (it solves scenario after scenario, so its cost per scenario-second
does not depend on ``B``) -- the table says so where it happened.

The ``ars`` part times one Adam-ARS oscillation epoch on IEEE 37 (the paper's config: 8
directions, so 16 episodes of 700 s + 50 s warm-up as one batch) on the torch and on the
OpenDSS backend (round-robin, best of ``--reps``) and splits each into the power flow and the
rest of the simulator.

``--solver dense sparse`` measures both torch solvers side by side (default ``auto``: sparse on
IEEE 8500, dense on the others, see docs/powerflow.md). ``--device cuda`` runs the torch backend on a GPU (when one is present); ``--dtype float32``
runs its iteration in complex64; ``--fuse`` adds, for every torch solver, the same backend with
``compiled=True`` (the iteration's elementwise part as fused C loops, derbench.grid.fused) to the
same round-robin (rows "... fused").
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from derbench.grid.feeder import load_feeder
from derbench.grid.opendss import OpenDSSBackend
from derbench.grid.profiles import derive_profiles
from derbench.grid.torch_backend import TorchBackend

Q_SWING, Q_PERIOD_S, S_RATIO = 0.3, 12.0, 1.1


def synthetic_workload(feeder, batch: int, seconds: int, seed: int = 0):
    """``seconds`` x (load_kw, load_kvar, inv_kw, inv_kvar), each ``[batch, ...]`` float64: the
    profiles, PV exported, reactive power swinging +-30 % of the rating with a 12 s period."""
    prof = derive_profiles(feeder.name, len(feeder.load_names))
    rng = np.random.default_rng(seed)
    start = rng.integers(0, prof.length - seconds, size=batch)
    phase = rng.uniform(0.0, 2.0 * math.pi, size=(batch, 1))
    inv = feeder.inverter_load_index
    peak = feeder.load_kw[inv]
    ratio = feeder.load_kvar / np.maximum(feeder.load_kw, 1e-9)
    steps = []
    for t in range(seconds):
        idx = start + t
        kw = feeder.load_kw * prof.load[:, idx].T
        pv = peak * prof.pv[inv][:, idx].T
        q = Q_SWING * S_RATIO * peak * np.sin(2.0 * math.pi * t / Q_PERIOD_S + phase)
        steps.append(tuple(torch.as_tensor(x) for x in (kw, kw * ratio, -pv, q)))
    return steps, None


def recorded_workload(feeder, batch: int, seconds: int, seed: int = 0):
    """The injections an oscillation-attack training batch hands its power flow: the env
    (torch backend, training scenarios, no defence) runs ``batch`` scenarios and the solves of
    ``seconds`` controlled seconds from 10 s before the attack starts are recorded, with every
    scenario's regulator taps."""
    from derbench import make_env

    env = make_env(feeder=feeder.name, task="oscillation", batch_size=(batch,), seed=seed,
                   backend="torch", scenarios="train")
    sim, start = env.sim, env.cfg.attack_start_s - 10
    steps, solve = [], sim.backend.solve

    def record(load_kw, load_kvar, inv_kw, inv_kvar, rows=None):
        t = int(sim.t.min())
        if (rows is None or len(rows) == batch) and start <= t < start + seconds:
            steps.append(tuple(x.detach().to("cpu", torch.float64).clone()
                               for x in (load_kw, load_kvar, inv_kw, inv_kvar)))
        return solve(load_kw, load_kvar, inv_kw, inv_kvar, rows)

    sim.backend.solve = record
    td = env.reset()
    action = torch.zeros(batch, 3)
    while len(steps) < seconds and not bool(td["done"].all()):
        td = env.step(td.set("action", action))["next"]
    taps = torch.tensor([sc.taps for sc in sim.scenarios], dtype=torch.long)
    return steps[:seconds], (taps if taps.numel() else None)


class Runner:
    """One backend stepping through its own copy of the workload, timed chunk by chunk."""

    def __init__(self, backend, steps, warmup: int):
        self.backend, self.steps, self.t = backend, steps, 0
        self.ok, self.iters = True, []
        for s in steps[:warmup]:
            self._solve(s)
        self.t = warmup

    def _solve(self, s) -> None:
        self.ok &= bool(self.backend.solve(*s)[1].all())
        self.iters.append(getattr(self.backend, "iterations", 0))

    def chunk(self, n: int, device) -> float:
        """Wall seconds of the next ``n`` steps."""
        sync(device)
        t0 = time.perf_counter()
        for s in self.steps[self.t : self.t + n]:
            self._solve(s)
        sync(device)
        self.t += n
        return time.perf_counter() - t0


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def device_name(device) -> str:
    """The card (or "CPU") the torch backend runs on, for the table's header."""
    dev = torch.device(device)
    return torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU"


def part_table(args) -> None:
    print(f"load average at start {os.getloadavg()[0]:.2f}; torch threads {torch.get_num_threads()}; "
          f"torch backend on {device_name(args.device)}, OpenDSS on one CPU core")
    header = (f"{'feeder, solver':<24}{'B':>6}{'OpenDSS sim s/s':>17}{'torch sim s/s':>15}{'ratio':>8}"
              f"{'torch it/solve':>16}{'torch ms/solve':>16}")
    print(header)
    chunk = max(1, args.seconds // args.rounds)
    for name in args.feeders:
        f = load_feeder(name)
        for b in args.batch:
            n_dss = min(b, args.opendss_cap)
            make = recorded_workload if args.workload == "recorded" else synthetic_workload
            steps, taps = make(f, b, args.warmup + chunk * args.rounds)
            torch_runs = {}
            for solver in args.solver:
                for compiled in (False, True) if args.fuse else (False,):
                    tb = TorchBackend(f, b, device=args.device, tolerance=args.tolerance, dtype=args.dtype,
                                      solver=solver, compiled=compiled)
                    if taps is not None:
                        tb.set_taps(torch.arange(b), taps)
                    key = tb.solver + (" fused" if compiled else "")
                    torch_runs[key] = Runner(tb, [tuple(x.to(args.device) for x in s) for s in steps], args.warmup)
            ob = OpenDSSBackend(f, n_dss, tolerance=args.tolerance)
            if taps is not None:
                ob.set_taps(torch.arange(n_dss), taps[:n_dss])
            dss_run = Runner(ob, [tuple(x[:n_dss] for x in s) for s in steps], args.warmup)
            # Round-robin chunks, so that every backend sees the same machine load; the
            # median chunk of each counts.
            times = {k: [] for k in [*torch_runs, "opendss"]}
            for _ in range(args.rounds):
                for k, run in torch_runs.items():
                    times[k].append(run.chunk(chunk, args.device))
                times["opendss"].append(dss_run.chunk(chunk, "cpu"))
            for run in (*torch_runs.values(), dss_run):
                if not run.ok:
                    print(f"    warning: {run.backend.name} reported non-converged scenarios")
            wall_d = float(np.median(times["opendss"]))
            sim_d = n_dss * chunk / wall_d
            note = f"  (OpenDSS measured at B={n_dss})" if n_dss < b else ""
            for solver, run in torch_runs.items():
                wall_t = float(np.median(times[solver]))
                sim_t = b * chunk / wall_t
                iters = float(np.mean(run.iters[args.warmup :]))
                print(f"{name + ' ' + solver:<24}{b:>6}{sim_d:>17.0f}{sim_t:>15.0f}{sim_t / sim_d:>8.1f}"
                      f"{iters:>16.1f}{1e3 * wall_t / chunk:>16.3f}{note}", flush=True)
                if args.profile:
                    profile(run.backend, run.steps[-5:], name, b)
            dss_run.backend.close()
            del torch_runs, dss_run
    print(f"load average at end {os.getloadavg()[0]:.2f}")


def profile(tb, steps, name, b) -> None:
    from torch.profiler import profile as torch_profile

    with torch_profile() as prof:
        for s in steps:
            tb.solve(*s)
    print(f"--- profile: {name} B={b}, {len(steps)} solves ---")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


def part_ars(args) -> None:
    from derbench.algos.config import apply_overrides, paper_config
    from derbench.algos.run import feeder_env_factory, make_trainer

    cfg = paper_config("adam-ars", "oscillation", seed=0)
    runs = {}
    settings = {"torch": {"backend": "torch"}, "opendss": {"backend": "opendss"}}
    if args.fuse:  # (CPU only; "per-call": without the run loop, derbench.envs.run_loop)
        settings["compiled"] = {"backend": "compiled"}
        settings["compiled per-call"] = {"backend": "compiled"}
    for backend_name, overrides in settings.items():
        run_cfg = apply_overrides(cfg, overrides)
        device = args.device if backend_name == "torch" else "cpu"  # (compiled, OpenDSS: the CPU)
        algo = make_trainer(run_cfg, feeder_env_factory(run_cfg, device))
        if backend_name == "compiled per-call":
            algo.env.sim._loop_in_c = False
        backend = algo.env.sim.backend
        # (the torch backend's solve goes through solve_power, which the fused simulator calls)
        entry = "solve_power" if hasattr(backend, "solve_power") else "solve"
        solve, spent = getattr(backend, entry), [0.0, 0]

        def timed(*a, _solve=solve, _spent=spent, **kw):
            t = time.perf_counter()
            out = _solve(*a, **kw)
            _spent[0] += time.perf_counter() - t
            _spent[1] += 1
            return out

        setattr(backend, entry, timed)
        algo.step()  # warm-up epoch
        runs[backend_name] = (algo, spent, [], [])
    for _ in range(args.reps):  # round-robin
        for algo, spent, walls, pf in runs.values():
            spent[0], spent[1] = 0.0, 0
            t = time.perf_counter()
            algo.step()
            walls.append(time.perf_counter() - t)
            pf.append(spent[0])
    rows = tuple(runs["torch"][0].env.batch_size)[0]
    best = {}
    for name, (_, spent, walls, pf) in runs.items():
        k = int(np.argmin(walls))
        best[name] = walls[k]
        print(f"Adam-ARS oscillation epoch on IEEE 37, {name} backend ({rows} rows, {spent[1]} power "
              f"flows): best of {args.reps} {walls[k]:.3f} s = power flow {pf[k]:.3f} s + rest of the "
              f"simulator and the policy {walls[k] - pf[k]:.3f} s")
    print(f"epoch ratio OpenDSS / torch: {best['opendss'] / best['torch']:.2f}"
          + (f", torch / compiled: {best['torch'] / best['compiled']:.2f}, OpenDSS / compiled: "
             f"{best['opendss'] / best['compiled']:.2f}, compiled per-call / compiled: "
             f"{best['compiled per-call'] / best['compiled']:.2f}" if args.fuse else "")
          + f" (load average {os.getloadavg()[0]:.2f})")


def part_env(args) -> None:
    """A feeder (``--env-feeder``, IEEE 8500 by default) through the whole environment: wall
    seconds per simulated second of a ``B``-row oscillation batch at a 30 % share (IEEE 8500:
    10 s warm-up, then the attack from 20 s, 60 s; the others: the default 50 s + 700 s
    episode), the OpenDSS backend and each torch solver, round-robin over ``--reps`` rounds
    (median)."""
    from derbench import make_env

    name = args.env_feeder
    b = args.env_batch or args.ieee8500_batch or 32
    short = dict(warmup_s=10, episode_s=60, attack_start_s=20) if name == "ieee8500" else {}
    settings = {"opendss": dict(backend="opendss")}
    for solver in args.solver:
        settings[f"torch {solver}"] = dict(backend="torch", device=args.device, extra={"solver": solver})
        if args.fuse:
            settings[f"compiled {solver}"] = dict(backend="compiled", extra={"solver": solver})
    envs = {k: make_env(feeder=name, task="oscillation", batch_size=(b,), seed=0, attack_share=0.3,
                        **short, **kw) for k, kw in settings.items()}
    cfg = next(iter(envs.values())).cfg
    seconds = cfg.warmup_s + cfg.episode_s
    times = {k: [] for k in envs}
    for _ in range(args.reps):
        for k, env in envs.items():
            action = torch.zeros(b, 3, device=env.device)
            sync(env.device)
            t = time.perf_counter()
            td = env.reset()
            while not bool(td["done"].all()):
                td = env.step(td.set("action", action))["next"]
            sync(env.device)
            times[k].append(time.perf_counter() - t)
    ref = float(np.median(times["opendss"]))
    print(f"{name} env, B={b}, {seconds} simulated s per row, torch on {device_name(args.device)} "
          f"(load average {os.getloadavg()[0]:.2f})")
    for k, ts in times.items():
        med = float(np.median(ts))
        print(f"  {k:<22} {med / seconds:.4f} s per simulated second   OpenDSS / this {ref / med:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["table", "ars"], choices=["table", "ars", "env"])
    ap.add_argument("--feeders", nargs="+", default=["ieee37", "ieee123"])
    ap.add_argument("--batch", nargs="+", type=int, default=[1, 32, 256, 1024])
    ap.add_argument("--ieee8500-batch", type=int, default=32, help="B of the IEEE 8500 row (0: none)")
    ap.add_argument("--env-feeder", default="ieee8500", help="feeder of the env part")
    ap.add_argument("--env-batch", type=int, default=0, help="B of the env part (0: --ieee8500-batch)")
    ap.add_argument("--seconds", type=int, default=30, help="timed simulated seconds per backend")
    ap.add_argument("--rounds", type=int, default=5, help="round-robin chunks the seconds are cut in")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--tolerance", type=float, default=1e-6)
    ap.add_argument("--opendss-cap", type=int, default=1024)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workload", default="recorded", choices=["recorded", "synthetic"])
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"], help="torch backend precision")
    ap.add_argument("--solver", nargs="+", default=["auto"], choices=["auto", "dense", "sparse"],
                    help="torch backend solvers, each measured in the same round-robin")
    ap.add_argument("--compiled", "--fuse", dest="fuse", action="store_true",
                    help="also measure the compiled engine (every torch solver's C loops), same round-robin")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if "table" in args.parts:
        part_table(args)
        if args.ieee8500_batch:
            # (synthetic: recording would first simulate 240 s of the 8500-node env)
            big = argparse.Namespace(**{**vars(args), "feeders": ["ieee8500"], "batch": [args.ieee8500_batch],
                                        "seconds": 6, "rounds": 3, "warmup": 2, "workload": "synthetic"})
            part_table(big)
    if "ars" in args.parts:
        part_ars(args)
    if "env" in args.parts:
        part_env(args)


if __name__ == "__main__":
    main()
