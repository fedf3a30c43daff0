"""Host round trips per simulated second of an engine (what a GPU run would wait for).

On a GPU every value the host reads back from the device (``bool(t)``, ``t.item()``,
``t.tolist()``, ``int(t)``, ``float(t)``, ``t.cpu()``, ``t.numpy()``) and every op whose output
size depends on the data (``nonzero``, boolean-mask indexing) waits for the device to finish:
a synchronisation that also forbids CUDA-graph capture. This counts them on the CPU by
wrapping those methods, over whole episodes, and prints them per simulated second:

    python benchmarks/host_syncs.py [--feeder ieee37] [--task oscillation] [--batch 16] [--engine torch]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import sys

import torch

import derbench

READS = ("__bool__", "item", "tolist", "__int__", "__float__", "__index__", "cpu", "numpy", "nonzero")


def _caller() -> str:
    """The innermost derbench frame outside this file: ``module:line``."""
    f = sys._getframe(2)
    while f is not None and "/derbench/" not in f.f_code.co_filename.replace("\\", "/"):
        f = f.f_back
    return "?" if f is None else f"{f.f_code.co_filename.split('/derbench/')[-1]}:{f.f_lineno}"


@contextlib.contextmanager
def counting(counts: collections.Counter, where: collections.Counter | None = None):
    saved = {name: getattr(torch.Tensor, name) for name in READS}

    def wrap(name, fn):
        def counted(self, *a, **kw):
            counts[name] += 1
            if where is not None:
                where[f"{name} at {_caller()}"] += 1
            return fn(self, *a, **kw)
        return counted

    try:
        for name, fn in saved.items():
            setattr(torch.Tensor, name, wrap(name, fn))
        yield counts
    finally:
        for name, fn in saved.items():
            setattr(torch.Tensor, name, fn)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="ieee37")
    ap.add_argument("--task", default="oscillation")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--engine", default="torch", choices=("torch", "compiled", "opendss"))
    ap.add_argument("--where", action="store_true", help="also list the call sites")
    args = ap.parse_args()
    env = derbench.make_env(feeder=args.feeder, task=args.task, batch_size=(args.batch,), seed=0,
                            backend=args.engine)
    td = env.reset()
    counts: collections.Counter = collections.Counter()
    where: collections.Counter = collections.Counter()
    with counting(counts, where if args.where else None):
        for _ in range(env.cfg.n_steps):
            td = env.step(td.set("action", torch.zeros(args.batch, 3)))["next"]
    seconds = env.cfg.episode_s
    total = sum(counts.values())
    print(f"{args.feeder} {args.task}, {args.engine} engine, B = {args.batch}: {total / seconds:.1f} host "
          f"reads per simulated second ({total} over {seconds} s, warm-up excluded)")
    for name, k in counts.most_common():
        print(f"  {name:10s} {k / seconds:7.2f} per s")
    for site, k in where.most_common(20):
        print(f"  {k / seconds:7.2f} per s  {site}")


if __name__ == "__main__":
    main()
